"""MIMIC-III v1.4: reading, cohort, ventilation label, covariates, environments, synthetic cohort."""
