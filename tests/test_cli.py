"""The command line: help, version, and one-line errors with exit code 2 for bad input."""

import csv
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest



def run_cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "ctrnetx.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=300)


def test_help_lists_every_command():
    r = run_cli("--help")
    assert r.returncode == 0
    for cmd in ("synth", "train", "calibrate", "calibrate-all", "demo", "robot", "selftrain", "convert", "evaluate", "audit", "export"):
        assert cmd in r.stdout
    v = run_cli("--version")
    assert v.returncode == 0 and v.stdout.startswith("ctrnetx ")


@pytest.fixture(scope="module")
def good_episode(render_episode):
    return render_episode(seed=2, frames=3, width=160, height=120)


@pytest.fixture(scope="module")
def random_model(tmp_path_factory, panda):
    from ctrnetx.models.keypoint_net import KeypointNet, KeypointNetConfig
    from ctrnetx.models.store import save_model

    kp = panda.keypoint_set("ctrnetx")
    net = KeypointNet(KeypointNetConfig(keypoint_names=list(kp.names), part_names=list(panda.part_names), input_width=160, input_height=128), pretrained=False)
    path = str(tmp_path_factory.mktemp("model") / "random.safetensors")
    save_model(net, path)
    return path


def _copy(src, tmp_path):
    dst = str(tmp_path / "ep")
    shutil.copytree(src, dst)
    return dst


def _rewrite_joints(ep, fn):
    path = os.path.join(ep, "joints.csv")
    with open(path) as f:
        rows = list(csv.reader(f))
    rows = fn(rows)
    with open(path, "w", newline="") as f:
        csv.writer(f).writerows(rows)


def _assert_one_line_error(r, *words):
    assert r.returncode == 2, r.stdout + r.stderr
    # what a terminal shows: the text after the last carriage return of each line (progress bars erase themselves)
    lines = [ln.split("\r")[-1] for ln in r.stderr.split("\n")]
    lines = [ln for ln in lines if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), r.stderr
    assert "Traceback" not in r.stderr
    for w in words:
        assert w in lines[0]


def test_missing_episode(tmp_path, random_model):
    _assert_one_line_error(run_cli("calibrate", str(tmp_path / "nope"), "--out", str(tmp_path / "o"), "--model", random_model), "not found")


def test_missing_camera(good_episode, tmp_path, random_model):
    ep = _copy(good_episode, tmp_path)
    os.remove(os.path.join(ep, "camera.json"))
    _assert_one_line_error(run_cli("calibrate", ep, "--out", str(tmp_path / "o"), "--model", random_model), "camera")


def test_wrong_joint_count(good_episode, tmp_path, random_model):
    ep = _copy(good_episode, tmp_path)
    _rewrite_joints(ep, lambda rows: [r[:-1] for r in rows])
    _assert_one_line_error(run_cli("calibrate", ep, "--out", str(tmp_path / "o"), "--model", random_model), "joint columns")


def test_nan_joint(good_episode, tmp_path, random_model):
    ep = _copy(good_episode, tmp_path)
    _rewrite_joints(ep, lambda rows: rows[:1] + [[rows[1][0], "nan", *rows[1][2:]]] + rows[2:])
    _assert_one_line_error(run_cli("calibrate", ep, "--out", str(tmp_path / "o"), "--model", random_model), "NaN")


def test_missing_and_unreadable_images(good_episode, tmp_path, random_model):
    ep = _copy(good_episode, tmp_path)
    first = sorted(os.listdir(os.path.join(ep, "images")))[0]
    os.remove(os.path.join(ep, "images", first))
    _assert_one_line_error(run_cli("calibrate", ep, "--out", str(tmp_path / "o"), "--model", random_model), "missing")
    with open(os.path.join(ep, "images", first), "wb") as f:
        f.write(b"not an image")
    _assert_one_line_error(run_cli("calibrate", ep, "--out", str(tmp_path / "o"), "--model", random_model), "cannot read image")


def test_intrinsics_size_mismatch(good_episode, tmp_path, random_model):
    ep = _copy(good_episode, tmp_path)
    path = os.path.join(ep, "camera.json")
    with open(path) as f:
        cam = json.load(f)
    cam["width"] = 640
    with open(path, "w") as f:
        json.dump(cam, f)
    _assert_one_line_error(run_cli("calibrate", ep, "--out", str(tmp_path / "o"), "--model", random_model), "camera.json says")


def test_too_few_keypoints_keeps_a_record(good_episode, tmp_path, random_model):
    out = tmp_path / "o"
    r = run_cli("calibrate", good_episode, "--out", str(out), "--model", random_model, "--confidence", "0.99")
    _assert_one_line_error(r, "no camera pose")
    with open(out / "calibration.json") as f:
        rec = json.load(f)
    assert rec["T_cam_base"] is None and "at least 4" in rec["reason"] and len(rec["frames"]) == 3


def test_bad_options(tmp_path):
    _assert_one_line_error(run_cli("synth", str(tmp_path / "s"), "--regime", "bogus", "--num", "1"), "unknown regime")
    _assert_one_line_error(run_cli("synth", str(tmp_path / "s"), "--size", "12by3"), "size")
    _assert_one_line_error(run_cli("robot", "no_such_robot"), "unknown robot")
    bad = tmp_path / "settings.yaml"
    bad.write_text("randomization: {lighting: {p_shadows: 1}}\n")
    _assert_one_line_error(run_cli("synth", str(tmp_path / "s"), "--settings", str(bad)), "unknown setting randomization.lighting.p_shadows")
    bad.write_text("frame_doubtful_consensus: 0\n")
    _assert_one_line_error(run_cli("calibrate", str(tmp_path / "ep"), "--out", str(tmp_path / "o"), "--settings", str(bad)), "unknown setting frame_doubtful_consensus")
    bad.write_text("mode: single\n")
    _assert_one_line_error(run_cli("calibrate", str(tmp_path / "ep"), "--out", str(tmp_path / "o"), "--settings", str(bad)), "setting mode has its own command-line option")
    _assert_one_line_error(run_cli("calibrate-all", str(tmp_path), "--out", str(tmp_path / "o"), "--settings", str(bad)), "setting mode has its own command-line option")
    _assert_one_line_error(run_cli("selftrain", "--data", str(tmp_path / "nothing"), "--out", str(tmp_path / "run")), "no episodes")
    _assert_one_line_error(run_cli("convert", str(tmp_path), "--format", "ctrnetx-panda", "--out", str(tmp_path / "ep")), "info.json")


@pytest.mark.parametrize("distortion, message", [([0.1, 0.0, 0.0], "3 coefficients"), (["a", 0, 0, 0, 0], "list of numbers")])
def test_bad_distortion_is_one_line_before_detection(good_episode, tmp_path, distortion, message):
    from ctrnetx.data.episode import load_episode
    from ctrnetx.errors import InputError

    ep = _copy(good_episode, tmp_path)
    with open(os.path.join(ep, "camera.json")) as f:
        cam = json.load(f)
    cam["distortion"] = distortion
    with open(os.path.join(ep, "camera.json"), "w") as f:
        json.dump(cam, f)
    with pytest.raises(InputError, match=message):
        load_episode(ep)
    _assert_one_line_error(run_cli("calibrate", ep, "--out", str(tmp_path / "out")), message)


def test_calibrate_all_records_failures_and_resumes(good_episode, tmp_path, random_model):
    root = tmp_path / "many"
    root.mkdir()
    shutil.copytree(good_episode, root / "a")
    shutil.copytree(good_episode, root / "b")
    os.remove(root / "b" / "camera.json")
    out = tmp_path / "out"
    r = run_cli("calibrate-all", str(root), "--out", str(out), "--model", random_model)
    assert r.returncode == 0, r.stderr
    with open(out / "summary.csv") as f:
        rows = {row["episode"]: row for row in csv.DictReader(f)}
    assert rows["b"]["status"] == "error" and "camera" in rows["b"]["reason"]
    # a random network may or may not find a pose; either way the row must say which, consistently
    with open(out / "a" / "calibration.json") as f:
        res = json.load(f)
    if res["T_cam_base"] is None:
        assert rows["a"]["status"] == "no_pose" and rows["a"]["reason"] and rows["a"]["T_cam_base"] == ""
    else:
        assert rows["a"]["status"] == "ok" and np.allclose(json.loads(rows["a"]["T_cam_base"]), res["T_cam_base"], atol=1e-6)
    before = (out / "a" / "calibration.json").stat().st_mtime_ns
    assert run_cli("calibrate-all", str(root), "--out", str(out), "--model", random_model).returncode == 0
    assert (out / "a" / "calibration.json").stat().st_mtime_ns == before  # skipped, not redone
    # --strict tells scripts that an episode failed
    r = run_cli("calibrate-all", str(root), "--out", str(out), "--model", random_model, "--strict")
    assert r.returncode == 1 and "--strict" in r.stderr
    # a result made with other settings is not reused
    r = run_cli("calibrate-all", str(root), "--out", str(out), "--model", random_model, "--mode", "single")
    assert r.returncode == 0 and "calibrated again" in r.stdout
    with open(out / "a" / "calibration.json") as f:
        res = json.load(f)
    assert res["mode"] == "single"
    with open(out / "summary.csv") as f:
        row = {r["episode"]: r for r in csv.DictReader(f)}["a"]
    assert row["frames_doubtful"] == (str(res["frame_verdicts"]["doubtful"]) if "frame_verdicts" in res else "")


def test_demo_runs_end_to_end_with_the_shipped_model(tmp_path):
    r = run_cli("demo", "--out", str(tmp_path / "demo"), "--frames", "6")
    assert r.returncode == 0, r.stderr
    assert "error against ground truth: ADD" in r.stdout and "verdict:" in r.stdout
    with open(tmp_path / "demo" / "calibration" / "calibration.json") as f:
        rec = json.load(f)
    assert len(rec["frames"]) == 6 and rec["T_cam_base"] is not None
    assert (tmp_path / "demo" / "calibration" / "overlay.mp4").exists()


def test_calibrate_refine_records_the_refinement(good_episode, tmp_path):
    out = tmp_path / "o"
    r = run_cli("calibrate", good_episode, "--out", str(out), "--refine", "--refine-steps", "5", "--no-outline")
    assert r.returncode == 0, r.stderr
    assert "refinement: soft IoU" in r.stdout
    with open(out / "calibration.json") as f:
        rec = json.load(f)
    ref = rec["refine"]
    assert ref["frames"] == 3 and ref["soft_iou_after"] >= ref["soft_iou_before"]
    assert rec["T_cam_base"] != ref["T_cam_base_before"]


def test_calibrate_says_where_results_went_and_replaces_stale_overlays(good_episode, tmp_path):
    out = tmp_path / "o"
    (out / "overlays").mkdir(parents=True)
    stale = out / "overlays" / "00099.png"
    stale.write_bytes(b"old")
    mine = out / "notes.txt"
    mine.write_text("keep")
    r = run_cli("calibrate", good_episode, "--out", str(out), "--no-video", "--overlays", "2")
    assert r.returncode == 0, r.stderr
    assert not stale.exists() and mine.exists()
    assert "were replaced" in r.stdout and "overlays: 2 PNGs" in r.stdout and "verdict:" in r.stdout
    assert len(list((out / "overlays").glob("*.png"))) == 2
    with open(out / "calibration.json") as f:
        outline = json.load(f)["outline"]
    # the starts the outline alignment chose between, the keypoint estimate first, one chosen
    starts = outline["starts"]
    assert starts[0]["start"] == "keypoints" and [s["chosen"] for s in starts].count(True) == 1
    assert outline["start"] in [s["start"] for s in starts] and all(0 <= s["keypoint_agreement"] <= 1 for s in starts if "skipped" not in s)


def test_single_mode_prints_and_writes_a_verdict_per_frame(good_episode, tmp_path):
    out = tmp_path / "single"
    moving = tmp_path / "moving.yaml"
    moving.write_text("frame_doubtful_consensus_m: 0  # a camera that moves\n")
    r = run_cli("calibrate", good_episode, "--out", str(out), "--mode", "single", "--no-video", "--overlays", "1", "--settings", str(moving))
    assert r.returncode == 0, r.stderr
    with open(out / "calibration.json") as f:
        res = json.load(f)
    assert res["settings"]["frame_doubtful_consensus_m"] == 0 and res["settings"]["mode"] == "single"
    assert not any("other frames' poses" in reason for fr in res["frames"] if fr.get("verdict") for reason in fr["verdict"]["reasons"])
    counts = res["frame_verdicts"]
    posed = [fr for fr in res["frames"] if fr["T_cam_base"] is not None]
    assert counts["usable"] + counts["doubtful"] == len(posed) > 0
    assert all(fr["verdict"]["label"] in ("usable", "doubtful") and "edge_share" in fr["verdict"] for fr in posed)
    assert f"frames: {counts['usable']} usable, {counts['doubtful']} doubtful" in r.stdout
    chosen = res["frame_outline"]["chosen"]
    assert sum(chosen.values()) == len(posed) and set(chosen) <= {"all keypoints", "without end_effector", "tracked outline"}
    assert all(fr["keypoints_from"] in chosen for fr in posed)
    n = chosen.get("without end_effector", 0)
    assert (f"{n} frame poses rest on the keypoints without end_effector" in r.stdout) == (n > 0)
    track = res["frame_outline"].get("track")
    assert (track is not None) == res["settings"]["outline_frame_track"]
    if track:
        assert f"{len(track['won_frames'])} of {len(posed)} frame poses are the fit from the pose of the frame" in r.stdout
        assert len(track["won_from"]) == len(track["won_frames"]) and all(a != b and res["frames"][b]["T_cam_base"] is not None for a, b in zip(track["won_frames"], track["won_from"]))
        assert {i for i, fr in enumerate(res["frames"]) if fr.get("keypoints_from") == "tracked outline"} <= set(track["won_frames"])


def test_calibrate_on_a_dataset_root_says_it_holds_episodes(good_episode, tmp_path):
    root = os.path.dirname(os.path.dirname(good_episode))
    _assert_one_line_error(run_cli("calibrate", root, "--out", str(tmp_path / "o")), "holds 1", "episode_00000")


def test_selftrain_errors_are_one_line(good_episode, tmp_path, random_model):
    _assert_one_line_error(run_cli("selftrain", "--data", good_episode, "--out", str(tmp_path / "r1"), "--method", "bogus"), "unknown self-training method")
    # an untrained model finds no keypoints that agree with one pose: nothing to learn from
    r = run_cli("selftrain", "--data", good_episode, "--out", str(tmp_path / "r2"), "--init", random_model, "--steps", "1", "--rounds", "1", "--source-frames", "3")
    _assert_one_line_error(r, "no episode gave pseudo-labels")
    # without --source, labelled synthetic frames at the episode's size are rendered into the run folder
    assert "rendering 3 labelled synthetic frames at 160x120" in r.stdout
    from ctrnetx.data.frames import list_frames

    assert len(list_frames([str(tmp_path / "r2" / "source")])) == 3
    assert os.path.exists(tmp_path / "r2" / "labels_0.json")  # the record of why is kept


def test_adapt_without_pseudo_labels_goes_on_with_the_starting_model(good_episode, tmp_path, random_model, capsys):
    from pathlib import Path

    from ctrnetx.cli import _adapt_to_episode
    from ctrnetx.errors import InputError

    # an untrained model: no keypoints agree with one pose, so nothing to adapt on
    assert _adapt_to_episode(Path(good_episode), tmp_path / "adapt", Path(random_model), steps=1, source_frames=2) is None
    assert "adaptation skipped, calibrating with the starting model: no episode gave pseudo-labels" in capsys.readouterr().out
    with pytest.raises(InputError, match="episode folder not found"):
        _adapt_to_episode(tmp_path / "nothing", tmp_path / "adapt2", None)


def test_an_adapted_calibration_reports_at_least_the_starting_models_uncertainty(good_episode, capsys):
    from pathlib import Path

    from ctrnetx.cli import _with_starting_sigma
    from ctrnetx.data.episode import load_episode
    from ctrnetx.models.store import load_model
    from ctrnetx.pipeline.calibrate import CalibrationConfig, calibrate
    from ctrnetx.robot.spec import load_robot

    cfg = CalibrationConfig(mode="single", outline=False, bootstrap=20)
    floored = _with_starting_sigma(Path(good_episode), None, cfg)
    robot = load_robot("panda")
    start = calibrate(load_episode(good_episode, robot.joint_names), robot, load_model(None), CalibrationConfig(outline=False, bootstrap=20), progress=False)
    unc = start.summary["uncertainty"]
    assert floored.sigma_floor_translation_m == unc["sigma_translation_m"] > 0  # the starting model's batch 1-sigma
    assert floored.sigma_floor_rotation_deg == unc["sigma_rotation_deg"] > 0
    assert np.allclose(np.reshape(floored.sigma_reference_pose, (4, 4)), start.T_cam_base)  # the pose the adapted model learns from
    assert floored.mode == "single" and cfg.sigma_floor_translation_m == 0.0 and cfg.sigma_reference_pose is None  # the rest as given
    assert "the floor of the adapted one's" in capsys.readouterr().out


@pytest.mark.parametrize("start, words", [
    ({"start": "depth x0.8", "depth_scale": 0.8}, "the keypoint estimate with its depth x0.8"),
    ({"start": "turned -4 deg about camera y", "rotation_deg": -4.0, "axis": "y"}, "the keypoint estimate turned -4 deg about the camera's y axis"),
    ({"start": "single frames"}, "single frames' poses combined"),
    ({"start": "single frames", "judged_by_edges": True}, "the frame's own fit (single mode's pose)"),
])
def test_the_console_names_whichever_outline_start_won(start, words, capsys):
    from ctrnetx.cli import _print_calibration

    first = {"start": "keypoints", "depth_scale": 1.0, "edge_share": 0.90, "keypoint_agreement": 0.63, "chosen": False}
    won = {**start, "edge_share": 0.93, "keypoint_agreement": 0.64, "chosen": True}
    outline = {"starts": [first, won], "kept": True, "edge_share_before": 0.9, "edge_share_after": 0.95, "frames": 37, "moved_translation_m": 0.02, "moved_rotation_deg": 1.0, "seconds": 3.0}
    _print_calibration({"T_cam_base": np.eye(4).tolist(), "frames_used": 10, "frames_total": 10, "keypoints_used": 100, "reprojection_error_px": {"mean": 1.0}, "outline": outline})
    out = capsys.readouterr().out
    assert f"started from {words}" in out
    assert "93 % of its outline on edges vs 90 %" in out


def test_many_doubtful_frames_suggest_adapting_the_model():
    from ctrnetx.cli import ADAPT_HINT_DOUBTFUL_SHARE, _adapt_hint

    assert _adapt_hint({"frame_verdicts": {"usable": 70, "doubtful": 30}}).startswith("hint: 30 of 100 frame poses are doubtful; --adapt")
    few = int(100 * ADAPT_HINT_DOUBTFUL_SHARE) - 1
    assert _adapt_hint({"frame_verdicts": {"usable": 100 - few, "doubtful": few}}) is None
    assert _adapt_hint({"frame_verdicts": {"usable": 0, "doubtful": 0}}) is None
    assert _adapt_hint({"verdict": {"label": "doubtful"}}) is None  # batch mode: --adapt gains little there
