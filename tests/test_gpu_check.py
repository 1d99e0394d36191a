"""bench/gpu_check.py, the prepared GPU run: its --cpu mode end to end (every part reports, the markdown rows
are written), and its driver's handling of a part that fails, runs past its cap or finds the budget spent."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "bench" / "gpu_check.py"
sys.path.insert(0, str(SCRIPT.parent))

import gpu_check  # noqa: E402


def _run(tmp_path: Path, *args: str) -> tuple[subprocess.CompletedProcess, dict[str, dict]]:
    proc = subprocess.run([sys.executable, str(SCRIPT), "--cpu", "--out", str(tmp_path / "rows.md"), *args],
                          cwd=ROOT, capture_output=True, text=True, timeout=900,
                          env={**os.environ, "MUJOCO_GL": "egl", "OUT": str(tmp_path / "unused")})
    results = [json.loads(line[len("RESULT "):]) for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    return proc, {r["part"]: r for r in results}


def _assert_written(tmp_path: Path, results: dict[str, dict]) -> None:
    rows = [line for line in (tmp_path / "rows.md").read_text().splitlines() if line.startswith("| ")][1:]
    assert [row.split(" | ")[0].removeprefix("| ") for row in rows] == list(results)
    assert [json.loads(line) for line in (tmp_path / "rows.jsonl").read_text().splitlines()] == list(results.values())


def test_cpu_mode_runs_every_part_and_writes_the_rows(tmp_path):
    proc, results = _run(tmp_path)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    assert list(results) == [p.name for p in gpu_check.PARTS]
    for part in gpu_check.PARTS:
        r = results[part.name]
        if part.gpu_only:
            assert r["status"] == "skipped" and part.gpu_only in r["summary"], r
        else:
            assert r["ok"] and r["status"] == "ok" and r["summary"], r
    assert results["smoke_cache"]["compute_dtype"] == "float32" and results["smoke_train"]["loss"] > 0
    assert results["bench_training"]["speedup"] > 0 and results["bench_training"]["mfu"] is None  # no GPU peak
    assert {"window_over_step", "episode_preloaded_over_step"} <= set(results["bench_loader"])
    assert set(results["bench_stall"]["over_none"]) == {"read"}  # no copy to a device on a CPU
    assert results["bench_stall"]["background_buffers"]["read"] > 0  # the background ran while steps were timed
    assert [(r["batch"], r["dtype"]) for r in results["bench_sampler"]["rows"]] == [(1, "fp32"), (16, "fp32")]
    assert 0 < results["bench_cache_build"]["steady_ratio"]
    _assert_written(tmp_path, results)
    assert (tmp_path / "rows_logs" / "smoke_train.log").read_text().startswith("$ worlddit train")
    assert not (tmp_path / "unused").exists()  # --out wins over $OUT


@pytest.mark.sim
@pytest.mark.slow
def test_cpu_mode_runs_the_gpu_parts_when_named(tmp_path):
    """torchrun (gloo), the eval episode and the simulator on Mesa's EGL: what --cpu skips unless named."""
    proc, results = _run(tmp_path, "--parts", "smoke_torchrun,smoke_eval,bench_sim")
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    assert list(results) == ["smoke_cache", "smoke_train", "smoke_torchrun", "smoke_eval", "bench_sim"]
    assert all(r["ok"] for r in results.values()), results
    assert results["smoke_torchrun"]["ddp_backend"] == "gloo"
    assert results["smoke_eval"]["steps"] == gpu_check.CPU.eval_steps
    assert results["bench_sim"]["renderer"] and results["bench_sim"]["rendered"]["steps_per_s"] > 0
    _assert_written(tmp_path, results)


@pytest.fixture
def check(tmp_path):
    return gpu_check.Check(gpu_check.CPU, tmp_path / "work", tmp_path / "rows.md", 600.0, "gpu_check --test")


def _fails(c):
    raise ValueError("no such thing")


def _busy(c):
    while True:  # until the cap's alarm
        pass


def test_a_failure_and_a_timeout_are_reported_and_the_next_part_runs(check, capsys):
    parts = [gpu_check.Part("fails", _fails, 10), gpu_check.Part("busy", _busy, 0.2),
             gpu_check.Part("fine", lambda c: {"summary": "done", "value": 1}, 10),
             gpu_check.Part("later", lambda c: c.needs("fails"), 10)]
    rows = [gpu_check.run_part(check, p, named=False) for p in parts]
    printed = [json.loads(line[len("RESULT "):]) for line in capsys.readouterr().out.splitlines()
               if line.startswith("RESULT ")]
    assert printed == rows
    assert [(r["status"], r["ok"]) for r in rows] == [("failed", False), ("timeout", False), ("ok", True),
                                                      ("skipped", False)]
    assert rows[0]["error"] == "ValueError: no such thing" and "cut off at its cap" in rows[1]["error"]
    assert rows[2]["value"] == 1 and "needs fails, which did not pass" in rows[3]["summary"]
    assert gpu_check.summarize(rows) == {"ok": ["fine"], "failed": ["fails", "busy"], "skipped": ["later"]}
    table = check.out.read_text()
    assert "| fails | failed | ValueError: no such thing |" in table and "| fine | ok | done |" in table


def test_a_spent_budget_skips_the_rest_and_gpu_parts_skip_on_a_cpu(check):
    check.deadline = check.start + gpu_check.MIN_PART_S / 2
    row = gpu_check.run_part(check, gpu_check.Part("fine", lambda c: {"summary": "done"}, 10), named=False)
    assert row["status"] == "skipped" and "budget" in row["summary"]
    gpu = gpu_check.Part("gpu", lambda c: {"summary": "done"}, 10, gpu_only="CUDA")
    assert "needs CUDA" in gpu_check.run_part(check, gpu, named=False)["summary"]
    assert gpu_check.summarize([row]) == {"ok": [], "failed": [], "skipped": ["fine"]}


def test_named_parts_bring_the_parts_they_need():
    assert [p.name for p in gpu_check.select(["smoke_compile"])] == ["smoke_cache", "smoke_train", "smoke_compile"]
    assert [p.name for p in gpu_check.select(["bench_sampler"])] == ["bench_sampler"]
    with pytest.raises(SystemExit, match="unknown parts"):
        gpu_check.select(["bench_nothing"])


def test_an_out_file_that_is_not_an_earlier_section_is_not_overwritten(tmp_path, monkeypatch):
    page = tmp_path / "GPU_RESULTS.md"
    page.write_text("# GPU results\n")
    monkeypatch.setattr(sys, "argv", ["gpu_check.py", "--cpu", "--out", str(page)])
    with pytest.raises(SystemExit, match="would be overwritten"):
        gpu_check.main()
    assert page.read_text() == "# GPU results\n"
