"""Simulator worker processes: one LIBERO environment per process, driven by commands over a pipe.

The runner sends each worker one command at a time and collects replies; a worker that raises answers
("error", message) and rebuilds its environment on the next reset; a worker that dies or stops answering
is replaced by a fresh process and its outstanding command answered ("error", message). Either way the
episode it was running is marked as an error and the run goes on.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import time
from multiprocessing.connection import wait
from typing import Callable, Iterable, TypedDict

import numpy as np


class Observation(TypedDict):
    """What a worker sends back per step: raw frames as rendered and the robot state."""

    primary: np.ndarray  # (H, W, 3) uint8, agentview, in the protocol's image convention
    wrist: np.ndarray  # (H, W, 3) uint8, eye-in-hand
    ee: np.ndarray  # (6,) eef position + axis-angle
    gripper: np.ndarray  # (2,) finger positions


_UNSTABLE_WARNINGS = ("mjWARN_BADQACC", "mjWARN_BADQPOS", "mjWARN_BADQVEL")


class SimulationUnstable(RuntimeError):
    """MuJoCo flagged a diverging simulation (it silently resets the state when that happens)."""


class SimulatorEnv:
    """Worker-side environment: the shared LIBERO wrapper, observations reduced to raw frames and state."""

    def __init__(self, suite: str, task_index: int):
        from simulator import LiberoEnv

        self._env = LiberoEnv(suite, task_index, render=True)

    @property
    def libero(self):
        """The wrapped `simulator.LiberoEnv`, for privileged reads (object poses) by in-process diagnostics."""
        return self._env

    def reset(self, init_index: int) -> Observation:
        obs = self._env.reset(init_index)
        self._warnings = self._instability_warnings()
        return self._observe(obs)

    def step(self, action: np.ndarray) -> tuple[Observation, bool]:
        obs, _, done, _ = self._env.step(action)
        if self._instability_warnings() > self._warnings:
            raise SimulationUnstable("MuJoCo reported a bad qacc/qpos/qvel (simulation diverged)")
        return self._observe(obs), bool(done)

    def close(self) -> None:
        self._env.close()

    def _instability_warnings(self) -> int:
        import mujoco

        data = self._env.raw.sim.data._data  # MuJoCo counts warnings per MjData; robosuite does not raise on them
        return sum(int(data.warning[getattr(mujoco.mjtWarning, w)].number) for w in _UNSTABLE_WARNINGS)

    @staticmethod
    def _observe(obs: dict) -> Observation:
        from simulator import frames_from_obs, state_from_obs

        state = state_from_obs(obs)
        if not (np.isfinite(state["ee"]).all() and np.isfinite(state["gripper"]).all()):
            raise SimulationUnstable("non-finite robot state")
        return {**frames_from_obs(obs), "ee": state["ee"], "gripper": state["gripper"]}


EnvFactory = Callable[[str, int], SimulatorEnv]  # (suite, task_index) -> env; picklable (sent to workers)


def _serve(conn, env_factory: EnvFactory) -> None:
    """Worker main loop: ("reset", (suite, task, init)) -> Observation; ("step", action) -> (Observation, done)."""
    env, env_task = None, None
    try:
        while True:
            cmd, arg = conn.recv()
            if cmd == "close":
                return
            try:
                if cmd == "reset":
                    suite, task, init_index = arg
                    if env_task != (suite, task):
                        if env is not None:
                            env.close()
                        env, env_task = None, None  # nothing stale is kept if the factory raises
                        env, env_task = env_factory(suite, task), (suite, task)
                    reply = env.reset(init_index)
                elif cmd == "step":
                    reply = env.step(arg)
                else:
                    raise ValueError(f"unknown command {cmd!r}")
            except Exception as e:
                # The environment may be inconsistent now: drop it, the next reset builds a fresh one.
                if env is not None:
                    with contextlib.suppress(Exception):
                        env.close()
                env, env_task = None, None
                conn.send(("error", f"{type(e).__name__}: {e}"))
            else:
                conn.send(("ok", reply))
    except (EOFError, KeyboardInterrupt):  # the runner went away
        return
    finally:
        if env is not None:
            with contextlib.suppress(Exception):
                env.close()


class EnvPool:
    """`size` worker processes (multiprocessing spawn: safe with CUDA and EGL in the parent), slots 0..size-1."""

    def __init__(self, size: int, env_factory: EnvFactory = SimulatorEnv, reply_timeout_s: float = 600.0):
        self._ctx = mp.get_context("spawn")
        self._factory, self._timeout = env_factory, reply_timeout_s
        self._procs, self._conns = [None] * size, [None] * size
        self._deadline = [float("inf")] * size
        self.restarts = 0
        for slot in range(size):
            self._spawn(slot)

    @property
    def size(self) -> int:
        return len(self._procs)

    def send(self, slot: int, cmd: str, arg=None) -> None:
        try:
            self._conns[slot].send((cmd, arg))
        except (BrokenPipeError, ConnectionResetError, EOFError):
            pass  # it died: the next receive reports that
        self._deadline[slot] = time.monotonic() + self._timeout

    def receive(self, must: Iterable[int], may: Iterable[int] = ()) -> dict[int, tuple[str, object]]:
        """Replies, each slot having one command outstanding: every slot of `must`, plus those of `may` that
        are ready by then (with `must` empty: at least one of `may`). A dead or silent worker yields an error."""
        must, may = set(must), set(may) - set(must)
        replies: dict[int, tuple[str, object]] = {}
        while True:
            now = time.monotonic()
            for slot in (must | may) - replies.keys():
                if now > self._deadline[slot]:
                    replies[slot] = self._replace(slot, f"worker sent no reply in {self._timeout:.0f} s")
            outstanding = (must | may) - replies.keys()
            if not outstanding:
                return replies
            satisfied = must <= replies.keys() and bool(replies or not may)
            timeout = 0 if satisfied else max(0.0, min(self._deadline[s] for s in outstanding) - now)
            by_conn = {self._conns[s]: s for s in outstanding}
            for conn in wait(list(by_conn), timeout):
                replies[by_conn[conn]] = self._recv(by_conn[conn])
            if satisfied:
                return replies

    def close(self) -> None:
        for conn in self._conns:
            with contextlib.suppress(OSError, EOFError):
                conn.send(("close", None))
        for slot, proc in enumerate(self._procs):
            proc.join(timeout=30)
            if proc.is_alive():
                proc.kill()
                proc.join()
            self._conns[slot].close()

    def __enter__(self) -> "EnvPool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _spawn(self, slot: int) -> None:
        parent, child = self._ctx.Pipe()
        proc = self._ctx.Process(target=_serve, args=(child, self._factory), daemon=True, name=f"eval-env-{slot}")
        proc.start()
        child.close()  # so the parent sees EOF when the worker dies
        self._procs[slot], self._conns[slot] = proc, parent

    def _recv(self, slot: int) -> tuple[str, object]:
        try:
            return self._conns[slot].recv()
        except (EOFError, OSError):
            self._procs[slot].join(timeout=10)
            return self._replace(slot, f"worker process died (exit code {self._procs[slot].exitcode})")

    def _replace(self, slot: int, message: str) -> tuple[str, object]:
        proc = self._procs[slot]
        if proc.is_alive():
            proc.kill()
        proc.join()
        self._conns[slot].close()
        self._spawn(slot)
        self.restarts += 1
        self._deadline[slot] = float("inf")
        return ("error", message)
