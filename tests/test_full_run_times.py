"""benchmarks/full_run_times.py sums a stage-time log into the run's parts."""

import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "full_run_times.py"


def test_parts_per_task_and_machine_with_reruns_counted_once(tmp_path: Path) -> None:
    log = tmp_path / "times.tsv"
    log.write_text("\n".join([
        "train@cartpole-bc\t2026-01-01T00:00:00Z\t100",
        "# note: a pause",
        "train@cartpole-bc\t2026-01-01T01:00:00Z\t360",  # the re-run counts, the first run goes to reruns
        "setup_data@native-lunarlander-paper\t2026-01-01T02:00:00Z\t3600",
        "switch_train@lower-torch-lunarlander-env_index-bc\t2026-01-01T03:00:00Z\t1800",
        "test_switch_evaluate@lower-torch-acrobot-orthogonal_test-icil\t2026-01-01T04:00:00Z\t900",
    ]) + "\n")
    out = subprocess.run([sys.executable, str(SCRIPT), str(log)], check=True, capture_output=True, text=True).stdout
    lines = dict(line.split(": ") for line in out.splitlines())
    assert lines["full_run_hours[grid cartpole]"] == "0.10"
    assert lines["full_run_hours[setup study native lunarlander]"] == "1.00"
    assert lines["full_run_hours[setup study lower-torch lunarlander]"] == "0.50"
    assert lines["full_run_hours[setup study lower-torch acrobot]"] == "0.25"
    assert lines["full_run_hours[setup study lower-torch]"] == "0.75"
    assert lines["reruns_hours"] == "0.03"
