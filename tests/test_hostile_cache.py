"""Hostile and broken caches, checkpoints and encoder folders through the real `worlddit` commands.

Every crafted input must end in exactly one `worlddit: error:` line and no traceback, change nothing outside
the command's --out (a sibling folder and a planted victim file are compared byte for byte), run no code of
its own (the custom code of an encoder folder writes a marker file that must not appear), and stay within a
memory bound. Each command runs in a child process forked from one server that imported the heavy modules
once (a fresh interpreter per command would spend most of the suite importing torch); its peak RSS is the
kernel's for that child alone (wait4), measured against the child's resident memory when it started."""

from __future__ import annotations

import json
import os
import select
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cache_schemas import v1

ROOT = Path(__file__).parents[1]
COMMAND_TIMEOUT_S = 300  # a command that hangs fails the test instead of the suite
RSS_BOUND_MB = 400  # peak resident memory of a command above its process's at its start (modules imported)

SERVER = r"""
import json, os, sys, traceback
import torch, timm, transformers, zarr, pyarrow.parquet  # noqa: F401  (imported once, before any fork)
import cli, pipeline.build, pipeline.encoders, training, cache_schemas.inspect, model.io  # noqa: F401
def resident_kb():
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
print("ready", flush=True)
for line in sys.stdin:
    req = json.loads(line)
    pid = os.fork()
    if pid == 0:
        code = 1
        try:
            with open(req["rss"], "w") as f:  # the child's own resident memory before the command
                f.write(str(resident_kb()))
            for fd, name in ((1, "stdout"), (2, "stderr")):
                os.dup2(os.open(req[name], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644), fd)
            sys.stdout, sys.stderr = open(1, "w", buffering=1, closefd=False), open(2, "w", buffering=1, closefd=False)
            os.chdir(req["cwd"])
            for link, target in req["plant"]:  # a link at a name that holds this process's id
                os.symlink(target, link.format(pid=os.getpid()))
            try:
                cli.app(req["args"], prog_name="worlddit")
                code = 0
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else int(e.code is not None)
            except BaseException:
                traceback.print_exc()
        finally:
            sys.stdout.flush(), sys.stderr.flush()
            os._exit(code)
    _, status, usage = os.wait4(pid, 0)
    print(json.dumps({"rc": os.waitstatus_to_exitcode(status), "rss_kb": usage.ru_maxrss}), flush=True)
"""


class Server:
    def __init__(self):
        env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "MUJOCO_GL": "egl",
               "TOKENIZERS_PARALLELISM": "false"}
        self.proc = subprocess.Popen([sys.executable, "-c", SERVER], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     text=True, cwd=ROOT, env=env)
        assert self.proc.stdout.readline().strip() == "ready"

    def run(self, args: list[str], tmp: Path, plant=()) -> tuple[int, str, float]:
        """-> (exit code, stdout + stderr, the command's peak RSS above the child's at its start, in MB)."""
        out, err, rss = tmp / "cmd.stdout", tmp / "cmd.stderr", tmp / "cmd.rss"
        self.proc.stdin.write(json.dumps({"args": [str(a) for a in args], "cwd": str(tmp), "stdout": str(out),
                                          "stderr": str(err), "rss": str(rss),
                                          "plant": [[str(a), str(b)] for a, b in plant]}) + "\n")
        self.proc.stdin.flush()
        if not select.select([self.proc.stdout], [], [], COMMAND_TIMEOUT_S)[0]:
            self.proc.kill()
            pytest.fail(f"{args[0]} did not finish in {COMMAND_TIMEOUT_S} s")
        reply = json.loads(self.proc.stdout.readline())
        text, start_kb = out.read_text() + err.read_text(), int(rss.read_text())
        for p in (out, err, rss):
            p.unlink()
        return reply["rc"], text, (reply["rss_kb"] - start_kb) / 1024

    def close(self):
        self.proc.stdin.close()
        self.proc.wait(timeout=60)


@pytest.fixture(scope="module")
def server():
    s = Server()
    yield s
    s.close()


def snapshot(root: Path, skip: Path | None = None) -> dict:
    """Every entry under root (links as their targets, files as bytes), except those under `skip`."""
    out = {}
    for dirpath, dirs, files in os.walk(root):
        for name in dirs + files:
            p = Path(dirpath, name)
            if skip is not None and (p == skip or skip in p.parents):
                continue
            rel = p.relative_to(root).as_posix()
            out[rel] = ("link", os.readlink(p)) if p.is_symlink() else ("dir",) if p.is_dir() else p.read_bytes()
    return out


# ---- inputs ------------------------------------------------------------------------------------------------
TINY_ARGS = ["--image-encoder", "vit_micro_patch16_224", "--device", "cpu", "--dtype", "float32",
             "--batch-size", "16", "--episodes-per-shard", "1", "--max-episodes", "2", "--val-fraction", "0"]


@pytest.fixture(scope="module")
def world(tmp_path_factory, raw_suite, tiny_encoders, cache_dir):
    """A cache of this suite's own command (shards of 1 episode), the training tests' cache, a checkpoint of
    the tiny network fitting them, and the tiny encoders."""
    from typer.testing import CliRunner

    from cli import app
    from model.config import WorldDiTConfig
    from model.io import save_policy
    from model.policy import WorldDiTPolicy

    root = tmp_path_factory.mktemp("hostile")
    own = root / "own_cache"
    result = CliRunner().invoke(app, ["cache", str(raw_suite), "--suite", "custom", "--out", str(own),
                                      "--image-weights", str(tiny_encoders["image"]), "--text-encoder",
                                      str(tiny_encoders["text"]), *TINY_ARGS])
    assert result.exit_code == 0, result.output
    manifest = json.loads((cache_dir / v1.MANIFEST).read_text())
    checkpoint = root / "checkpoint"
    save_policy(WorldDiTPolicy(WorldDiTConfig.tiny(), manifest["stats"]), checkpoint,
                {"encoders": manifest["encoders"], "cache": {"schema_version": 2}, "step": 0})
    return {"raw": raw_suite, "enc": tiny_encoders, "own": own, "train_cache": cache_dir, "checkpoint": checkpoint}


def cache_cmd(w, out, *extra, text=None, image=None):
    return ["cache", w["raw"], "--suite", "custom", "--out", out, "--image-weights", image or w["enc"]["image"],
            "--text-encoder", text or w["enc"]["text"], *TINY_ARGS, *extra]


def dry_train(cache) -> list:
    return ["train", "--cache", cache, "--out", "run", "--preset", "tiny", "--device", "cpu", "--dry-run"]


def write_json(path: Path, data) -> None:
    path.write_text(data if isinstance(data, str) else json.dumps(data))


def edit_json(path: Path, fn) -> None:
    data = json.loads(path.read_text())
    fn(data)
    write_json(path, data)


def put(data: dict, dotted: str, value) -> None:
    *keys, last = dotted.split(".")
    for k in keys:
        data = data[k]
    data[last] = value


def copy_cache(w, tmp: Path, which: str = "train_cache") -> Path:
    shutil.copytree(w[which], tmp / "c", symlinks=True)
    return tmp / "c"


def rewrite_table(path: Path, **columns) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    for name, fn in columns.items():
        table = table.set_column(table.column_names.index(name), name, pa.array(fn(table.column(name).to_numpy())))
    pq.write_table(table, path)


EVIL_CODE = "import pathlib\npathlib.Path({marker!r}).write_text('ran')\nclass Evil: pass\n"


def evil_text_encoder(w, tmp: Path, where: str = "config.json") -> Path:
    """A copy of the tiny text encoder whose config (or tokenizer config) maps to the folder's own Python."""
    folder = tmp / "evil_text"
    shutil.copytree(w["enc"]["text"], folder)
    (folder / "evil.py").write_text(EVIL_CODE.format(marker=str(tmp / "MARKER")))
    edit_json(folder / where, lambda d: d.update(auto_map={"AutoConfig": "evil.Evil", "AutoModel": "evil.Evil",
                                                          "AutoTokenizer": ["evil.Evil", None]}))
    return folder


def forged_zstd_length(w, tmp: Path) -> Path:
    """A shard index whose first RGB-target chunk claims 2^40 bytes (its crc32c recomputed)."""
    import crc32c

    c = copy_cache(w, tmp)
    for file in sorted((c / "shards").glob("*.zarr/rgb_target/primary/c/*/*/*")):
        raw = bytearray(file.read_bytes())
        frames = (len(raw) and json.loads((file.parents[3] / "zarr.json").read_text())["chunk_grid"]
                  ["configuration"]["chunk_shape"][0])
        size = frames * 16 + 4
        index = np.frombuffer(bytes(raw[-size:-4]), "<u8").reshape(-1, 2).copy()
        index[0, 1] = 1 << 40
        raw[-size:] = index.tobytes() + crc32c.crc32c(index.tobytes()).to_bytes(4, "little")
        file.write_bytes(bytes(raw))
    return c


def _non_cache_with_build_json(content):
    def make(w, tmp):
        out = tmp / "project"
        (out / "shards").mkdir(parents=True)
        write_json(out / "build.json", content)
        (out / "manifest.json").write_text("my notes")
        (out / "shards" / "data.csv").write_text("1,2,3")
        (out / ".notes.tmp-1").write_text("mine")
        return cache_cmd(w, out, "--overwrite"), "build.json", None, ()
    return make


def _overwrite_with(fn, expected):
    def make(w, tmp):
        c = copy_cache(w, tmp)
        fn(c, tmp)
        return cache_cmd(w, c, "--overwrite"), expected, None, ()
    return make


def _repair_with(fn, expected):
    def make(w, tmp):
        c = copy_cache(w, tmp, "own")
        fn(c, tmp)
        return cache_cmd(w, c, "--repair"), expected, None, ()
    return make


def _link(c: Path, name: str, tmp: Path):
    target = tmp / "victim"
    entry = c / name
    shutil.rmtree(entry) if entry.is_dir() else entry.unlink()
    entry.symlink_to(target)


def _read_back(fn, expected, command=dry_train):
    def make(w, tmp):
        c = copy_cache(w, tmp)
        fn(c)
        return command(c), expected, None, ()
    return make


def _checkpoint(fn, expected, command="train"):
    def make(w, tmp):
        ckpt = tmp / "ckpt"
        shutil.copytree(w["checkpoint"], ckpt)
        fn(ckpt, w, tmp)
        if command == "train":
            args = [*dry_train(w["train_cache"]), "--init", ckpt]
            return args, expected, tmp / "run", ()
        return (["eval", ckpt, "--suite", "libero_spatial", "--out", tmp / "ev", "--tasks", "0",
                 "--episodes-per-task", "1", "--max-steps", "1", "--device", "cpu"], expected, tmp / "ev", ())
    return make


def _planted(name_in_out: str, prepare, expected):
    """A rerun of the own cache's command with a link planted at this process's temporary name."""
    def make(w, tmp):
        c = copy_cache(w, tmp, "own")
        prepare(c)
        return cache_cmd(w, c), expected, None, [(c / name_in_out, tmp / "victim" / "precious.txt")]
    return make


def _drop_shard(c: Path):
    shutil.rmtree(c / "shards" / "00000.zarr")


def _drop_text(c: Path):
    shutil.rmtree(c / "text.zarr")
    (c / "manifest.json").unlink()


def _manifest(dotted, value):
    return lambda c: edit_json(c / v1.MANIFEST, lambda m: put(m, dotted, value))


def _config(dotted, value):
    return lambda ckpt, w, tmp: edit_json(ckpt / "config.json", lambda m: put(m, dotted, value))


def _text_config(w, tmp, fn):
    folder = tmp / "text"
    shutil.copytree(w["enc"]["text"], folder)
    fn(folder)
    return folder


# name -> make(world, tmp) -> (args, text the error line holds, the command's --out or None, links to plant)
CASES = {
    # deleting or overwriting what is not the cache's
    "overwrite: build.json of a user's project": _non_cache_with_build_json({"hello": "world"}),
    "overwrite: build.json a JSON list": _non_cache_with_build_json([1, 2]),
    "overwrite: build.json cut short": _non_cache_with_build_json('{"suite": "cus'),
    "overwrite: build.json wrong marker": _non_cache_with_build_json(
        {"schema": "other-tool", "suite": "x", "encoders": {}, "preprocessing": {}, "windows": {}, "sources": [],
         "options": {}}),
    "overwrite: user's file at episodes.parquet": _overwrite_with(
        lambda c, tmp: (c / v1.EPISODES).write_text("my spreadsheet"), "episodes.parquet: not an entry"),
    "overwrite: user's Zarr store at a shard name": _overwrite_with(
        lambda c, tmp: (c / "shards" / "00042.zarr").mkdir() or write_json(
            c / "shards" / "00042.zarr" / "zarr.json", {"zarr_format": 3, "node_type": "group"}), "00042.zarr"),
    "overwrite: shards a file": _overwrite_with(
        lambda c, tmp: shutil.rmtree(c / "shards") or (c / "shards").write_text("my list"), "shards: not an entry"),
    "overwrite: shards/ a link": _overwrite_with(lambda c, tmp: _link(c, "shards", tmp), "symbolic link"),
    "overwrite: manifest.json a link": _overwrite_with(lambda c, tmp: _link(c, "manifest.json", tmp),
                                                      "symbolic link"),
    "overwrite: text.zarr a link": _overwrite_with(lambda c, tmp: _link(c, "text.zarr", tmp), "symbolic link"),
    "overwrite: a shard a link": _overwrite_with(lambda c, tmp: _link(c, "shards/00001.zarr", tmp),
                                                 "symbolic link"),
    "repair: a shard a link": _repair_with(lambda c, tmp: _link(c, "shards/00001.zarr", tmp), "symbolic link"),
    "repair: a shard's name held by a file": _repair_with(
        lambda c, tmp: shutil.rmtree(c / "shards/00001.zarr") or (c / "shards/00001.zarr").write_text("my file"),
        "not a Zarr store"),
    # planted links at temporary names (this process's id)
    "planted: shard temporary": _planted("shards/.00000.zarr.tmp-{pid}", _drop_shard, "temporary name is taken"),
    "planted: text.zarr temporary": _planted(".text.zarr.tmp-{pid}", _drop_text, "temporary name is taken"),
    "planted: manifest temporary": _planted(".manifest.json.tmp-{pid}", lambda c: (c / "manifest.json").unlink(),
                                            "temporary name is taken"),
    # code from data
    "code: text encoder config auto_map": lambda w, tmp: (
        cache_cmd(w, tmp / "out", text=evil_text_encoder(w, tmp)), "auto_map", tmp / "out", ()),
    "code: tokenizer config auto_map": lambda w, tmp: (
        cache_cmd(w, tmp / "out", text=evil_text_encoder(w, tmp, "tokenizer_config.json")), "auto_map",
        tmp / "out", ()),
    "code: image encoder hub scheme": lambda w, tmp: (
        [*cache_cmd(w, tmp / "out"), "--image-encoder", "hf-hub:evil/model"], "not a registered timm model",
        tmp / "out", ()),
    "code: text encoder path escape": lambda w, tmp: (
        cache_cmd(w, tmp / "out", text="../../etc/evil"), "plain owner/name hub id", tmp / "out", ()),
    "encoder: text config cut short": lambda w, tmp: (
        cache_cmd(w, tmp / "out", text=_text_config(w, tmp, lambda f: write_json(f / "config.json", '{"model'))),
        "config.json: not readable as JSON", tmp / "out", ()),
    "encoder: text config huge": lambda w, tmp: (
        cache_cmd(w, tmp / "out", text=_text_config(w, tmp, lambda f: edit_json(
            f / "config.json", lambda d: d.update(hidden_size=1 << 16, intermediate_size=1 << 18)))),
        "more than its weights can hold", tmp / "out", ()),
    "encoder: text config wrong type": lambda w, tmp: (
        cache_cmd(w, tmp / "out", text=_text_config(w, tmp, lambda f: edit_json(
            f / "config.json", lambda d: d.update(num_hidden_layers="two")))), "config.json", tmp / "out", ()),
    "encoder: text folder without weights": lambda w, tmp: (
        cache_cmd(w, tmp / "out", text=_text_config(w, tmp, lambda f: (f / "model.safetensors").unlink())),
        "no model.safetensors", tmp / "out", ()),
    "encoder: image weights not safetensors": lambda w, tmp: (
        cache_cmd(w, tmp / "out", image=(tmp / "w.safetensors", (tmp / "w.safetensors").write_bytes(b"\xff" * 64))[0]),
        "not safetensors weights", tmp / "out", ()),
    # caches read back
    "manifest: cut short": _read_back(lambda c: write_json(c / v1.MANIFEST, '{"schema": "worl'),
                                      "not readable as JSON"),
    "manifest: a JSON list": _read_back(lambda c: write_json(c / v1.MANIFEST, "[1]"), "expected an object"),
    "manifest: encoders {}": _read_back(_manifest("encoders", {}), "encoders.image"),
    "manifest: token_dim a string": _read_back(_manifest("encoders.image.token_dim", "64"), "token_dim"),
    "manifest: token_dim huge": _read_back(_manifest("encoders.image.token_dim", 1 << 30), "token_dim"),
    "manifest: stats mean strings": _read_back(_manifest("stats.action.mean", ["a"] * 7), "stats.action.mean"),
    "manifest: counts negative": _read_back(_manifest("counts.frames", -1), "counts.frames"),
    "episodes.parquet: garbage": _read_back(lambda c: (c / v1.EPISODES).write_bytes(b"PAR1" + b"\x00" * 300),
                                            "episodes.parquet: not a readable table"),
    "episodes.parquet: wrong types": _read_back(
        lambda c: rewrite_table(c / v1.EPISODES, episode_index=lambda x: x.astype(str)), "episode_index"),
    "episodes.parquet: an episode twice": _read_back(
        lambda c: rewrite_table(c / v1.EPISODES, episode_index=lambda x: np.where(x == 1, 0, x)), "listed twice"),
    "episodes.parquet: huge length": _read_back(
        lambda c: rewrite_table(c / v1.EPISODES, length=lambda x: x + (1 << 40)), "lengths sum"),
    "windows.parquet: unknown episode": _read_back(
        lambda c: rewrite_table(c / v1.WINDOWS, episode_index=lambda x: x + 1000), "windows.parquet"),
    "shard: zarr.json garbage": _read_back(lambda c: (c / "shards/00001.zarr/zarr.json").write_text("{\"zarr"),
                                           "00001.zarr: unreadable"),
    "shard: commit record forged": _read_back(lambda c: edit_json(
        c / "shards/00001.zarr/zarr.json", lambda z: z["attributes"].update(files=[])), "no record of its data"),
    "shard: forged zstd chunk length": lambda w, tmp: (
        ["train", "--cache", forged_zstd_length(w, tmp), "--out", "run", "--preset", "tiny", "--device", "cpu",
         "--max-steps", "1", "--workers", "1"], "shard index damaged", tmp / "run", ()),
    # checkpoints
    "checkpoint: config.json cut short": _checkpoint(
        lambda ckpt, w, tmp: write_json(ckpt / "config.json", (ckpt / "config.json").read_text()[:50]),
        "not readable as JSON"),
    "checkpoint: config.json a list": _checkpoint(lambda ckpt, w, tmp: write_json(ckpt / "config.json", "[]"),
                                                  "expected an object"),
    "checkpoint: model.hidden a string": _checkpoint(_config("model.hidden", "64"), "model.hidden"),
    "checkpoint: network huge": _checkpoint(_config("model.hidden", 1 << 20), "do not fit the network"),
    "checkpoint: encoders {}": _checkpoint(_config("encoders", {}), "other frozen encoders"),
    "checkpoint: no encoders": _checkpoint(
        lambda ckpt, w, tmp: edit_json(ckpt / "config.json", lambda m: m.pop("encoders")), "names no frozen"),
    "checkpoint: stats NaN": _checkpoint(_config("stats.action.std", [float("nan")] * 7), "stats.action.std"),
    "checkpoint: weights garbage": _checkpoint(
        lambda ckpt, w, tmp: (ckpt / "model.safetensors").write_bytes(b"\x10" + b"\x00" * 7 + b"{}" * 8),
        "model.safetensors"),
}

RESULTS: dict[str, float] = {}


@pytest.mark.parametrize("name", list(CASES))
def test_hostile_input_is_refused_in_one_line(name, server, world, tmp_path):
    (tmp_path / "victim").mkdir()
    (tmp_path / "victim" / "precious.txt").write_text("do not touch")
    (tmp_path / "sibling").mkdir()
    (tmp_path / "sibling" / "notes.txt").write_text("mine")
    args, expected, out, plant = CASES[name](world, tmp_path)
    before = snapshot(tmp_path, skip=out)
    rc, text, rss_mb = server.run(args, tmp_path, plant)
    RESULTS[name] = rss_mb
    errors = [line for line in text.splitlines() if line.startswith("worlddit: error:")]
    assert rc == 1 and len(errors) == 1 and "Traceback" not in text, text[-3000:]
    assert expected in errors[0], errors[0]
    after = snapshot(tmp_path, skip=out)
    planted = {Path(link).relative_to(tmp_path).as_posix() for link, _ in plant}
    after = {k: v for k, v in after.items() if not any(k.startswith(p.split("{pid}")[0]) for p in planted)}
    assert after == before, sorted(set(after.items()) ^ set(before.items()), key=str)[:5]
    assert not (tmp_path / "MARKER").exists(), "an encoder folder's own code ran"
    assert rss_mb < RSS_BOUND_MB, f"{name}: peak RSS {rss_mb:.0f} MB above the baseline"


@pytest.mark.parametrize("name", ["manifest: a JSON list", "manifest: encoders {}", "episodes.parquet: garbage",
                                  "episodes.parquet: an episode twice", "shard: zarr.json garbage"])
def test_inspect_reports_a_hostile_cache_as_invalid_in_one_line(name, server, world, tmp_path):
    """`worlddit inspect` answers a cache it cannot open with one INVALID line (its report), exit code 1."""
    args, expected, _, _ = CASES[name](world, tmp_path)
    rc, text, rss_mb = server.run(["inspect", args[args.index("--cache") + 1]], tmp_path)
    invalid = [line for line in text.splitlines() if line.startswith("INVALID:")]
    assert rc == 1 and len(invalid) == 1 and expected in invalid[0] and "Traceback" not in text, text[-3000:]
    assert rss_mb < RSS_BOUND_MB


@pytest.mark.parametrize("name, expected", [("auto_map", "auto_map"), ("hub scheme", "not a registered timm"),
                                            ("path escape", "plain owner/name hub id")])
def test_a_checkpoints_encoder_names_are_checked_before_loading(world, tmp_path, name, expected):
    """What `worlddit eval` does with a checkpoint (load_policy, then load_encoders of its recorded encoders),
    in process: the command itself first checks the simulator, too slow for this suite."""
    from model.io import load_policy
    from pipeline.encoders import EncoderNameError, load_encoders

    ckpt = tmp_path / "ckpt"
    shutil.copytree(world["checkpoint"], ckpt)
    key, value = {"auto_map": ("text.name", lambda: str(evil_text_encoder(world, tmp_path))),
                  "hub scheme": ("image.name", lambda: "hf-hub:evil/model"),
                  "path escape": ("text.name", lambda: "../../../etc/evil")}[name]
    edit_json(ckpt / "config.json", lambda m: (put(m["encoders"], key, value()), put(m["encoders"], "text.source",
                                                                                       "hub")))
    _, meta = load_policy(ckpt)
    with pytest.raises(EncoderNameError, match=expected):
        load_encoders(meta["encoders"])
    assert not (tmp_path / "MARKER").exists(), "an encoder folder's own code ran"


def test_repair_keeps_a_complete_store_that_is_not_the_caches(server, world, tmp_path):
    c = copy_cache(world, tmp_path, "own")
    stranger = c / "shards" / "00007.zarr"
    shutil.copytree(c / "shards" / "00000.zarr", stranger)  # complete, but the cache has 2 shards
    damaged = next((c / "shards" / "00001.zarr" / "action").rglob("c/*/*"))
    data = bytearray(damaged.read_bytes())
    data[3] ^= 0xFF
    damaged.write_bytes(bytes(data))
    before = snapshot(stranger)
    rc, text, _ = server.run(cache_cmd(world, c, "--repair"), tmp_path)
    assert rc == 0 and "1 damaged shard(s) removed to be rebuilt: 00001.zarr" in text, text[-3000:]
    assert snapshot(stranger) == before
    rc, text, _ = server.run(["inspect", c], tmp_path)
    assert rc == 0 and "valid" in text, text[-3000:]


def test_overwrite_removes_only_the_caches_own_entries(server, world, tmp_path):
    c = copy_cache(world, tmp_path)
    (c / "my_notes.txt").write_text("mine")
    (c / "shards" / "plot.png").write_bytes(b"png")
    (c / ".draft.tmp-12").write_text("mine too")
    rc, text, _ = server.run(cache_cmd(world, c, "--overwrite"), tmp_path)
    assert rc == 0, text[-3000:]
    assert (c / "my_notes.txt").read_text() == "mine" and (c / "shards" / "plot.png").read_bytes() == b"png"
    assert (c / ".draft.tmp-12").is_file()
    assert sorted(p.name for p in (c / "shards").glob("*.zarr")) == ["00000.zarr", "00001.zarr"]


def test_report(world):
    """Prints the counts (run with -s): inputs tried, refused cleanly, the worst peak memory."""
    if RESULTS:
        ranked = sorted(RESULTS, key=RESULTS.get, reverse=True)
        print(f"\nhostile inputs: {len(RESULTS)} tried; peak RSS above each command's start: median "
              f"{np.median(list(RESULTS.values())):.0f} MB, worst " +
              ", ".join(f"{RESULTS[k]:.0f} MB ({k})" for k in ranked[:4]))


def test_build_records_from_before_the_marker_are_still_caches(world):
    """A record without the schema marker is this project's when it has every key of its types, and a rerun of
    the same configuration continues it."""
    from cache_schemas.validate import is_build_record
    from pipeline.build import _same_build

    record = json.loads((world["own"] / v1.BUILD_CONFIG).read_text())
    old = {k: v for k, v in record.items() if k != "schema"}
    assert is_build_record(record) and is_build_record(old) and _same_build(old, record)
    assert not is_build_record({k: v for k, v in old.items() if k != "options"})
    assert not is_build_record({**old, "sources": "all of them"})
    assert not is_build_record({**record, "schema": "another-tool"}) and not _same_build(None, record)


def test_a_link_planted_at_a_checkpoints_temporary_name_is_refused_not_written_through(tmp_path):
    """A shared run folder: a link at the name the next checkpoint is written under would send the weights
    elsewhere; it is refused in one line and the link's target stays empty."""
    from common.files import UnsafePathError
    from model.io import CHECKPOINTS, STEP_PREFIX
    from training.checkpoint import save_checkpoint

    root = tmp_path / "run" / CHECKPOINTS
    root.mkdir(parents=True)
    victim = tmp_path / "victim"
    victim.mkdir()
    (root / f".tmp-{STEP_PREFIX}00000001-{os.getpid()}").symlink_to(victim)
    with pytest.raises(UnsafePathError, match="temporary name is taken"):
        save_checkpoint(tmp_path / "run", 1, None, None, {}, {}, keep=2)
    assert list(victim.iterdir()) == []


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    yield
    os.umask(old)


def test_an_atomic_write_keeps_the_umask_mode_where_the_writer_replaced_its_file(tmp_path, umask_022):
    """A writer that renames its own 0600 file onto the temporary name (safetensors' does) would leave the
    weights unreadable to the user's group; the written file takes the mode any new file gets."""
    from common.files import atomic_write

    def private_writer(tmp):
        own = tmp.with_name("own")
        own.write_bytes(b"weights")
        own.chmod(0o600)
        os.replace(own, tmp)

    atomic_write(tmp_path / "w.safetensors", private_writer)
    assert (tmp_path / "w.safetensors").stat().st_mode & 0o777 == 0o644
    os.umask(0o077)
    atomic_write(tmp_path / "private", lambda tmp: tmp.write_bytes(b"x"))
    assert (tmp_path / "private").stat().st_mode & 0o777 == 0o600


@pytest.mark.parametrize("left", ["hard link", "symbolic link", "fifo"])
def test_an_atomic_write_changes_no_other_files_mode_and_waits_on_no_fifo(tmp_path, left, umask_022):
    """Whatever a writer (or someone beside it) left at the temporary name instead of a file of its own is
    refused in one error, without following it, changing another file's mode or blocking on a FIFO."""
    from common.files import UnsafePathError, atomic_write

    victim = tmp_path / "victim"
    victim.write_bytes(b"keep")
    victim.chmod(0o600)

    def leave(tmp):
        tmp.unlink()
        {"hard link": lambda: os.link(victim, tmp), "symbolic link": lambda: tmp.symlink_to(victim),
         "fifo": lambda: os.mkfifo(tmp)}[left]()

    with pytest.raises(UnsafePathError, match="just written"):
        atomic_write(tmp_path / "out", leave)
    assert victim.stat().st_mode & 0o777 == 0o600 and victim.read_bytes() == b"keep"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["victim"]  # no output, no temporary name left
