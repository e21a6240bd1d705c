"""Stage `mimic_synthetic`: a synthetic cohort in MIMIC-III v1.4's schema (the default source)."""

from __future__ import annotations

from pathlib import Path

from icil.mimic.synthetic import generate
from icil.stage import atomic_dir, parse_args, setup


def main() -> None:
    args = parse_args("Generate a synthetic cohort in MIMIC-III v1.4's schema.", "out")
    params = setup(args.params, args.set)
    with atomic_dir(Path(args.out)) as tmp:
        rows = generate(tmp, params.mimic.synthetic)
    print(f"mimic_synthetic: {', '.join(f'{k} {v}' for k, v in rows.items())} rows (SYNTHETIC) in {args.out}")


if __name__ == "__main__":
    main()
