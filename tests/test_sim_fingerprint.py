"""The simulator pin and its check: the shipped fingerprint matches the installed simulator, a drift is caught
and named (in `check-sim`, and before `eval`'s first episode), and the perturbation suites are offered with
their base suite's protocol and their own words."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from importlib import metadata

import pytest

from simulator import fingerprint as fp
from simulator.protocol import MAX_POLICY_STEPS, SUITES
from simulator.tasks import eval_suites, init_states, suite_info, task_info

CANARY_BOWL = "akita_black_bowl_1"  # the bowl libero_spatial task 5 holds above its ramekin


def test_pinned_simulator_is_installed():
    """The install resolves the versions the fingerprint was recorded under (pyproject.toml's pin)."""
    reference = fp.load_fingerprint()["versions"]
    assert fp.simulator_versions() == reference
    assert metadata.version("mujoco") == "3.3.2"


@pytest.fixture(scope="module")
def canary_settled():
    """The canary task's first init state settled in the installed simulator (one scene build)."""
    return {fp.task_key(*fp.CANARY): fp.settle_task(*fp.CANARY, init_indices=[0])}


def _moved(record: dict, key: str, obj: str, dx: float) -> dict:
    moved = copy.deepcopy(record)
    for pose in moved["tasks"][key][obj]:
        pose[0] += dx
    return moved


@pytest.mark.sim
def test_shipped_fingerprint_matches_installed_simulator(canary_settled):
    reference = fp.load_fingerprint()["tasks"]
    found = fp.compare(reference, canary_settled, [0])
    assert found and not [d for d in found if d.beyond_tolerance]
    assert max(d.distance_m for d in found) < 1e-3  # seated objects agree far inside the tolerance
    # the premise itself: the bowl sits on the ramekin (centres within 3 cm in the plane)
    bowl = canary_settled[fp.task_key(*fp.CANARY)][CANARY_BOWL][0]
    ramekin = canary_settled[fp.task_key(*fp.CANARY)]["glazed_rim_porcelain_ramekin_1"][0]
    assert ((bowl[0] - ramekin[0]) ** 2 + (bowl[1] - ramekin[1]) ** 2) ** 0.5 < 0.03


@pytest.mark.sim
def test_moved_reference_is_caught_and_named(canary_settled):
    key = fp.task_key(*fp.CANARY)
    moved = _moved(fp.load_fingerprint(), key, CANARY_BOWL, 0.05)["tasks"]
    drifts = [d for d in fp.compare(moved, canary_settled, [0]) if d.beyond_tolerance]
    assert [(d.suite, d.task, d.init_index, d.object) for d in drifts] == [("libero_spatial", 5, 0, CANARY_BOWL)]
    assert drifts[0].distance_m == pytest.approx(0.05, abs=1e-3)
    assert "libero_spatial task 5 init state 0: akita_black_bowl_1 settles 5.0 cm" in str(drifts[0])


def test_compare_counts_a_missing_object_as_drift():
    pose = [0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0]
    reference = {"libero_goal/1": {"bowl": [pose], "plate": [pose]}}
    settled = {"libero_goal/1": {"bowl": [pose]}}
    drifts = [d for d in fp.compare(reference, settled, [0]) if d.beyond_tolerance]
    assert [d.object for d in drifts] == ["plate"]


def test_compare_measures_rotation():
    upright = [0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0]
    tipped = [0.0, 0.0, 1.0, 0.9659258, 0.2588190, 0.0, 0.0]  # 30 degrees about x
    [d] = fp.compare({"s/0": {"bowl": [upright]}}, {"s/0": {"bowl": [tipped]}}, [0])
    assert d.distance_m == 0.0 and d.angle_deg == pytest.approx(30.0, abs=0.01) and d.beyond_tolerance


def test_precheck_refuses_drift_in_one_line_unless_allowed(monkeypatch, tmp_path):
    """eval's precheck: the evaluated tasks' first init states and the canary; a drift is refused naming the
    task, the object, the distance and both sides' versions; --allow-sim-drift records it instead."""
    reference = fp.load_fingerprint()
    key = fp.task_key(*fp.CANARY)
    settled_canary = _moved(reference, key, CANARY_BOWL, 0.062)["tasks"][key]
    asked = []

    def settle_many(jobs, workers, desc):
        asked.extend((s, t, inits) for s, t, inits in jobs)
        return {fp.task_key(s, t): ({n: p[:1] for n, p in settled_canary.items()} if (s, t) == fp.CANARY else
                                    {n: p[:1] for n, p in reference["tasks"][fp.task_key(s, t)].items()})
                for s, t, _ in jobs}

    monkeypatch.setattr(fp, "settle_many", settle_many)
    # an earlier test's real precheck must not answer for this one, nor this one's drift for a later test
    monkeypatch.setattr(fp, "_PRECHECKED", {})
    with pytest.raises(fp.SimulatorDriftError) as refused:
        fp.precheck("libero_goal", [1, 4], allow_drift=False)
    message = str(refused.value)
    assert "\n" not in message
    assert "libero_spatial task 5 init state 0: akita_black_bowl_1 settles 6.2 cm" in message
    assert f"mujoco {metadata.version('mujoco')}" in message and "--allow-sim-drift" in message
    assert asked == [("libero_goal", 1, (0,)), ("libero_goal", 4, (0,)), ("libero_spatial", 5, (0,))]

    record = fp.precheck("libero_goal", [1], allow_drift=True)
    assert record["allowed_drift"] and [d["object"] for d in record["drift"]] == [CANARY_BOWL]
    assert record["versions"] == fp.simulator_versions()
    # a perturbation suite's scenes have no reference: only the canary is checked
    asked.clear()
    fp.precheck("libero_goal_lan", [1], allow_drift=True)
    assert asked == [("libero_spatial", 5, (0,))]


def test_fingerprint_covers_every_task_of_the_five_suites():
    record = fp.load_fingerprint()
    expected = {fp.task_key(s, i) for s in SUITES for i in range(10 if s != "libero_90" else 90)}
    assert set(record["tasks"]) == expected
    assert record["protocol"]["init_states"] == fp.FINGERPRINT_INIT_STATES
    assert all(len(p) == fp.FINGERPRINT_INIT_STATES for task in record["tasks"].values() for p in task.values())


def test_unreadable_fingerprint_is_one_line(tmp_path):
    bad = tmp_path / "fp.json"
    bad.write_text(json.dumps({"format": 99}))
    with pytest.raises(fp.FingerprintError, match="not a simulator fingerprint"):
        fp.check([fp.CANARY], init_states=1, fingerprint=bad)
    with pytest.raises(fp.FingerprintError, match="no reference for libero_goal_lan/1"):
        fp.check([("libero_goal_lan", 1)], init_states=1)
    older = fp.load_fingerprint()
    older["protocol"]["env_seeds"] = 0  # recorded when every reset was seeded 0: other fixture layouts
    bad.write_text(json.dumps(older))
    with pytest.raises(fp.FingerprintError, match="another reset protocol"):
        fp.check([fp.CANARY], init_states=1, fingerprint=bad)


@pytest.mark.sim
def test_check_sim_command_names_the_drifted_object(tmp_path):
    key = fp.task_key(*fp.CANARY)
    moved = tmp_path / "moved.json"
    moved.write_text(json.dumps(_moved(fp.load_fingerprint(), key, CANARY_BOWL, 0.05)))
    report = tmp_path / "report.json"
    done = subprocess.run([sys.executable, "-m", "cli", "check-sim", "--suites", "libero_spatial", "--tasks", "5",
                           "--init-states", "1", "--workers", "1", "--fingerprint", str(moved), "--report",
                           str(report)], capture_output=True, text=True, timeout=600)
    assert done.returncode == 1, done.stderr
    assert "DRIFT libero_spatial task 5:" in done.stdout and f"{CANARY_BOWL} init state 0: 5.0 cm" in done.stdout
    errors = [line for line in done.stderr.splitlines() if line.startswith("worlddit: error:")]
    assert len(errors) == 1 and "1 of 1 tasks settle differently" in errors[0] and "Traceback" not in done.stderr
    assert [d["object"] for d in json.loads(report.read_text())["drift"]] == [CANARY_BOWL]


def test_perturbation_suites_inherit_the_base_protocol_and_read_their_own_words():
    suites = eval_suites()
    assert list(suites)[:len(SUITES)] == list(SUITES)
    lan = suite_info("libero_goal_lan")
    assert (lan.base, lan.perturbation, lan.max_steps) == ("libero_goal", "lan", MAX_POLICY_STEPS["libero_goal"])
    # the paraphrase is the BDDL's, although LIBERO's task.language repeats the file name's words
    assert task_info("libero_goal_lan", 1).name == task_info("libero_goal", 1).name == "put_the_bowl_on_the_stove"
    assert task_info("libero_goal_lan", 1).language == "place the bowl on the stove"
    assert task_info("libero_goal", 1).language == "put the bowl on the stove"
    for name in ("libero_spatial_swap", "libero_spatial_object", "libero_spatial_with_mug", "libero_10_task"):
        assert name in suites
    # registered suites whose files are not installed are not offered
    assert "libero_spatial_env" not in suites and "libero_spatial_temp" not in suites
    # some perturbation suites ship fewer than 50 init states: all of them are offered
    assert len(init_states("libero_spatial_with_milk", 0)) == 10
    with pytest.raises(Exception, match="unknown suite"):
        suite_info("libero_spatial_nonsense")


def test_task_lists_do_not_start_the_simulator():
    """A LeRobot source looks its task names up here: robosuite (which warns on import) stays unimported."""
    code = ("import sys; from simulator.tasks import list_tasks; list_tasks('libero_90'); "
            "list_tasks('libero_goal_lan'); print('robosuite' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.stdout.strip() == "False" and "robosuite" not in done.stderr
