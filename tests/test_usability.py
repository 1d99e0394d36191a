"""A newcomer's mistakes and interruptions: nothing of theirs deleted, one line per refusal (no traceback), honest
splits, run folders accepted as checkpoints, plain progress lines in logs, Ctrl-C that saves and resumes exactly."""

from __future__ import annotations

import json
import shutil
import signal
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

import cli
from cache_schemas import open_cache
from common.progress import LineProgress
from common.records import describe_differences
from conftest import cache_args
from training import Trainer

runner = CliRunner()


def run(*args: str):
    return runner.invoke(cli.app, [str(a) for a in args])


def assert_one_line_refusal(result, *words: str) -> None:
    """Exit non-zero, the error as one last line `worlddit: error: ...` (progress lines may precede it), no
    traceback."""
    assert result.exit_code not in (0, None), result.output
    lines = [line for line in result.output.strip().splitlines() if line.strip()]
    errors = [line for line in lines if "error" in line.lower()]
    assert errors == [lines[-1]] and lines[-1].startswith("worlddit: error: "), result.output
    assert "Traceback" not in result.output and result.exc_info[0] is SystemExit
    for w in words:
        assert w in lines[-1], (w, lines[-1])


@pytest.fixture(scope="module")
def cache_dir(raw_suite, tiny_encoders, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("usability") / "cache"
    result = run(*cache_args(raw_suite, out, tiny_encoders))
    assert result.exit_code == 0, result.output
    return out


@pytest.fixture(scope="module")
def trained(cache_dir, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("usability") / "run"
    result = run("train", "--cache", cache_dir, "--out", out, "--preset", "tiny", "--max-steps", "4",
                 "--device", "cpu")
    assert result.exit_code == 0, result.output
    return out


# ---- nothing of the user's is deleted ------------------------------------------------------------------
def test_overwrite_never_deletes_a_folder_that_is_not_a_cache(raw_suite, tiny_encoders, tmp_path):
    target = tmp_path / "thesis"
    target.mkdir()
    (target / "chapter1.tex").write_text("months of work")
    result = run(*cache_args(raw_suite, target, tiny_encoders, "--overwrite"))
    assert_one_line_refusal(result, "not empty", "refusing")
    assert (target / "chapter1.tex").read_text() == "months of work"
    assert sorted(p.name for p in target.iterdir()) == ["chapter1.tex"]


def test_overwrite_of_a_cache_keeps_the_users_files_in_it(cache_dir, raw_suite, tiny_encoders, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(cache_dir, copy)
    (copy / "notes.txt").write_text("mine")
    result = run(*cache_args(raw_suite, copy, tiny_encoders, "--drop-noops"))
    # The mismatch names the option with its recorded and its new value.
    assert_one_line_refusal(result, "options.drop_noops: recorded False, now True", "--overwrite")
    result = run(*cache_args(raw_suite, copy, tiny_encoders, "--drop-noops", "--overwrite"))
    assert result.exit_code == 0, result.output
    assert (copy / "notes.txt").read_text() == "mine"
    # The disk check counts every frame: the other configuration's complete shards are not kept.
    frames = open_cache(copy).manifest["counts"]["frames"]
    assert "projected size" in result.output and f": {frames} frames still to write" in result.output


# ---- one line for every refusal -------------------------------------------------------------------------
def test_each_usual_mistake_is_one_line(cache_dir, trained, raw_suite, tiny_encoders, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    ckpt = trained / "checkpoints" / "last"
    mistakes = [
        (cache_args(tmp_path / "nowhere", tmp_path / "c1", tiny_encoders), ["does not exist"]),
        (cache_args(empty, tmp_path / "c2", tiny_encoders), ["*_demo.hdf5", "LeRobot"]),
        ([*cache_args(raw_suite, tmp_path / "c3", tiny_encoders), "--suite", "libero_spacial"],
         ["libero_spacial", "did you mean"]),
        ([*cache_args(raw_suite, tmp_path / "c4", tiny_encoders), "--val-fraction", "1.5"], ["[0, 1)"]),
        ([*cache_args(raw_suite, tmp_path / "c5", tiny_encoders), "--device", "gpu"], ["unknown device 'gpu'"]),
        (["train", "--cache", cache_dir, "--out", tmp_path / "r", "--preset", "small"], ["'small'", "tiny"]),
        (["eval", empty, "--suite", "libero_spatial", "--out", tmp_path / "e"], ["checkpoints/last"]),
        (["eval", ckpt, "--suite", "libero_spatial", "--out", tmp_path / "e", "--episodes-per-task", "60"],
         ["init states"]),
        (["eval", ckpt, "--suite", "libero_spatial", "--out", tmp_path / "e", "--tasks", "x"], ["integers"]),
        (["train", "--cache", cache_dir, "--out", tmp_path / "r", "--preset", "tiny", "--batch-size", "500"],
         ["fewer than one global batch", "--batch-size"]),
        (["train", "--cache", cache_dir, "--out", tmp_path / "r", "--preset", "tiny", "--rgb-patches", "10"],
         ["need a square number"]),
        (["params", "--preset", "big"], ["'big'"]),
        (["trian"], ["train"]),
    ]
    if not torch.cuda.is_available():
        mistakes.append((["train", "--cache", cache_dir, "--out", tmp_path / "r", "--preset", "tiny", "--device",
                          "cuda"], ["CUDA is not available"]))
    for args, words in mistakes:
        assert_one_line_refusal(run(*args), *words)


def test_debug_shows_the_traceback(tmp_path, tiny_encoders):
    empty = tmp_path / "empty"
    empty.mkdir()
    result = run("--debug", *cache_args(empty, tmp_path / "c", tiny_encoders))
    assert result.exit_code != 0 and result.exc_info[0] is not SystemExit  # the error itself, with its traceback
    assert str(empty) in str(result.exception)


# ---- honest splits, run folders ---------------------------------------------------------------------------
def test_empty_val_split_is_said_and_probe_falls_back_to_train(raw_suite, tiny_encoders, tmp_path):
    out = tmp_path / "noval"
    args = cache_args(raw_suite, out, tiny_encoders)
    args[args.index("--val-fraction") + 1] = "0"
    result = run(*args)
    assert result.exit_code == 0 and "0 val episodes" in result.output, result.output
    result = run("train", "--cache", out, "--out", tmp_path / "run", "--preset", "tiny", "--max-steps", "2",
                 "--device", "cpu")
    assert result.exit_code == 0 and "no validation loss" in result.output, result.output
    result = run("probe-inputs", tmp_path / "run", "--cache", out, "--windows", "4")  # a run folder
    assert result.exit_code == 0 and "probing the train split instead" in result.output, result.output


def test_few_episodes_at_the_default_fraction_warn_of_an_empty_val_split(raw_suite, tiny_encoders, tmp_path):
    args = cache_args(raw_suite, tmp_path / "c", tiny_encoders, "--max-episodes", "3")
    args[args.index("--val-fraction") + 1] = "0.02"
    result = run(*args)
    assert result.exit_code == 0 and "WARNING: the val split is empty" in result.output, result.output


# ---- logs ---------------------------------------------------------------------------------------------
def test_progress_is_plain_lines_when_not_a_terminal(trained, cache_dir, tmp_path):
    result = run("train", "--cache", cache_dir, "--out", tmp_path / "run", "--preset", "tiny", "--max-steps", "3",
                 "--device", "cpu")
    assert result.exit_code == 0 and "\r" not in result.output
    assert "train: 3/3 step (100%)" in result.output, result.output


def test_line_progress_writes_at_its_interval(capsys):
    bar = LineProgress(total=10, desc="work", unit="item", interval=3600.0)
    for _ in range(10):
        bar.update(1)
    assert capsys.readouterr().err == ""  # the interval has not passed: nothing yet
    bar.set_postfix(loss="0.5")
    bar.close()
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("work: 10/10 item (100%)") and "loss=0.5" in err


def test_differences_name_each_key_with_both_values():
    text = describe_differences({"a": {"b": 1, "c": [{"d": 2}]}}, {"a": {"b": 1, "c": [{"d": 3}], "e": 4}})
    assert text == "a.c[0].d: recorded 2, now 3; a.e: recorded (none), now 4"


# ---- Ctrl-C ---------------------------------------------------------------------------------------------
def test_interrupted_training_saves_and_resumes_exactly(cache_dir, tmp_path, monkeypatch):
    common = ["--cache", cache_dir, "--preset", "tiny", "--max-steps", "9", "--save-every", "100", "--device", "cpu",
              "--batch-size", "2"]
    assert run("train", "--out", tmp_path / "whole", *common).exit_code == 0
    step = Trainer.train_step

    def interrupted_at_5(self, batches):
        out = step(self, batches)
        if self.step == 5:
            signal.raise_signal(signal.SIGINT)  # as Ctrl-C: handled after this step
        return out

    monkeypatch.setattr(Trainer, "train_step", interrupted_at_5)
    result = run("train", "--out", tmp_path / "part", *common)
    assert result.exit_code == 130, result.output
    assert "interrupted at step 5/9" in result.output and "--resume" in result.output.splitlines()[-1]
    monkeypatch.undo()
    assert (tmp_path / "part" / "checkpoints" / "step_00000005").is_dir()
    assert run("train", "--out", tmp_path / "part", *common, "--resume").exit_code == 0
    a = load_file(str(tmp_path / "whole" / "checkpoints" / "last" / "model.safetensors"))
    b = load_file(str(tmp_path / "part" / "checkpoints" / "last" / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    steps = [json.loads(line)["step"] for line in (tmp_path / "part" / "metrics.jsonl").read_text().splitlines()]
    assert steps == list(range(1, 10))


def test_resume_after_a_crash_logs_each_step_once(cache_dir, tmp_path):
    common = ["--cache", cache_dir, "--preset", "tiny", "--max-steps", "8", "--save-every", "4", "--keep", "5",
              "--device", "cpu", "--batch-size", "2"]
    assert run("train", "--out", tmp_path / "whole", *common).exit_code == 0
    crashed = tmp_path / "crashed"
    (crashed / "checkpoints").mkdir(parents=True)
    shutil.copytree(tmp_path / "whole" / "checkpoints" / "step_00000004", crashed / "checkpoints" / "step_00000004")
    shutil.copy(tmp_path / "whole" / "metrics.jsonl", crashed)  # logged up to step 8: 5..8 were lost
    assert run("train", "--out", crashed, *common, "--resume").exit_code == 0
    steps = [json.loads(line)["step"] for line in (crashed / "metrics.jsonl").read_text().splitlines()]
    assert steps == list(range(1, 9))


# ---- damaged caches -------------------------------------------------------------------------------------
def test_a_flipped_byte_is_reported_quietly_and_repaired(cache_dir, raw_suite, tiny_encoders, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(cache_dir, copy)
    original = {p.relative_to(copy): p.read_bytes() for p in copy.rglob("*") if p.is_file()}
    chunk = sorted((copy / "shards" / "00001.zarr" / "image_tokens" / "primary").rglob("c/*/*/*"))[0]
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x10
    chunk.write_bytes(bytes(data))
    result = run("inspect", copy)
    assert result.exit_code == 1 and "00001.zarr/image_tokens/primary" in result.output
    assert "--repair" in result.output and "Task was destroyed" not in result.output
    result = run(*cache_args(raw_suite, copy, tiny_encoders, "--repair"))
    assert result.exit_code == 0 and "1 damaged shard(s) removed to be rebuilt: 00001.zarr" in result.output
    assert run("inspect", copy).exit_code == 0
    repaired = {p.relative_to(copy): p.read_bytes() for p in copy.rglob("*") if p.is_file()}
    assert repaired == original  # the rebuilt shard is byte for byte the one that was damaged


def test_rerun_and_repair_with_a_damaged_and_a_missing_shard(cache_dir, raw_suite, tiny_encoders, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(cache_dir, copy)
    original = {p.relative_to(copy): p.read_bytes() for p in copy.rglob("*") if p.is_file()}
    chunk = sorted((copy / "shards" / "00000.zarr" / "action").rglob("c/*/*"))[0]
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x10
    chunk.write_bytes(bytes(data))
    shutil.rmtree(copy / "shards" / "00002.zarr")
    result = run(*cache_args(raw_suite, copy, tiny_encoders))  # rewrites the missing shard, then meets the damage
    assert_one_line_refusal(result, "00000.zarr", "damaged", "--repair")
    result = run(*cache_args(raw_suite, copy, tiny_encoders, "--repair"))
    assert result.exit_code == 0 and "1 damaged shard(s) removed to be rebuilt: 00000.zarr" in result.output
    assert {p.relative_to(copy): p.read_bytes() for p in copy.rglob("*") if p.is_file()} == original


def test_a_worker_process_refusal_is_one_line(raw_suite, tiny_encoders, tmp_path):
    import h5py

    raw = tmp_path / "raw"
    shutil.copytree(raw_suite, raw)
    bad = sorted(raw.glob("*.hdf5"))[-1]
    with h5py.File(bad, "r+") as f:
        f["data/demo_1/actions"][0, 0] = float("nan")
    result = run(*cache_args(raw, tmp_path / "c", tiny_encoders, "--workers", "2"))
    assert_one_line_refusal(result, bad.name, "demo_1", "NaN")


def test_a_run_folder_with_a_dangling_last_means_its_newest_step(trained, tmp_path):
    from model.io import resolve_checkpoint

    run_dir = tmp_path / "run"
    shutil.copytree(trained, run_dir, symlinks=True)
    (run_dir / "checkpoints" / "last").unlink()
    (run_dir / "checkpoints" / "last").symlink_to("step_99999999")  # a crash between save and link
    newest = sorted((run_dir / "checkpoints").glob("step_*"))[-1]
    assert resolve_checkpoint(run_dir) == newest and resolve_checkpoint(run_dir / "checkpoints") == newest
    assert resolve_checkpoint(newest) == newest


def test_dtype_auto_depends_on_the_device_type_alone(monkeypatch):
    from pipeline.encoders import resolve_dtype

    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: True)  # a CPU that could run bf16 fast
    assert resolve_dtype("auto", torch.device("cpu")) == torch.float32
    assert resolve_dtype("auto", torch.device("cuda", 0)) == torch.bfloat16
    assert resolve_dtype("float16", torch.device("cpu")) == torch.float16


MAKE_TARGETS = ("cache", "inspect", "train", "pretrain", "finetune", "eval", "params", "demo", "demo-robustness",
                "demo-ablation", "demo-lerobot", "demo-language", "demo-language-probe", "demo-language-ablation")


def test_every_worlddit_line_of_the_makefile_names_a_command_and_options_the_cli_has():
    """`make -n` of the targets a user types (sub-makes included): each `worlddit` invocation's subcommand and
    every `--option` on it exist, so a renamed command or option cannot leave a target broken until it is run."""
    import re
    import subprocess

    import typer

    commands = typer.main.get_command(cli.app).commands
    text = subprocess.run(["make", "-n", "--no-print-directory", *MAKE_TARGETS], cwd=Path(cli.__file__).parent,
                          capture_output=True, text=True, check=True).stdout.replace("\\\n", " ")
    calls = re.findall(r"\bworlddit ([a-z][a-z-]*)([^;&|\n]*)", text)
    assert {name for name, _ in calls} >= {"cache", "train", "eval", "demo-data", "pretrain-encoder", "compare",
                                           "export-lerobot", "lerobot-libero-config", "compare-seeds"}, calls
    for name, rest in calls:
        assert name in commands, f"make runs `worlddit {name}`, which the CLI does not have"
        known = {opt for param in commands[name].params for opt in (*param.opts, *param.secondary_opts)}
        for option in re.findall(r"(?<![\w-])--[a-z][a-z-]*", rest):
            assert option in known, f"make runs `worlddit {name} ... {option}`, an option it does not have"
