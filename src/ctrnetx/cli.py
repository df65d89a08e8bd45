"""The `ctrnetx` command line. Each command parses its options and calls one library function.

Errors in the user's input (`InputError`) print one line and exit with code 2.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Optional

import typer

from ctrnetx import __version__
from ctrnetx.errors import InputError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False, help="Markerless camera-to-robot calibration (CtRNet-X).")


def _version(value: bool) -> None:
    if value:
        typer.echo(f"ctrnetx {__version__}")
        raise typer.Exit()


@app.callback()
def _root(version: Optional[bool] = typer.Option(None, "--version", callback=_version, is_eager=True, help="Print the version and exit.")) -> None:
    """Markerless camera-to-robot calibration (CtRNet-X)."""


@app.command("robot")
def robot_info(robot: str = typer.Argument("panda", help="Built-in robot name, robot spec .yaml or .urdf.")) -> None:
    """Show a robot's joints, parts and keypoint sets."""
    from ctrnetx.robot import load_robot

    r = load_robot(robot)
    typer.echo(f"robot {r.name}: {r.num_joints} joints, {len(r.link_names)} links, base {r.base_link}")
    lim = r.joint_limits
    for name, (lo, hi) in zip(r.joint_names, lim):
        typer.echo(f"  joint {name:24s} [{lo:+.3f}, {hi:+.3f}]")
    for part, links in r.parts.items():
        typer.echo(f"  part  {part:24s} {', '.join(links)}")
    for set_name in r.keypoint_set_names:
        if set_name == "surface":
            typer.echo("  keypoint set surface: 4 points sampled on each link mesh")
            continue
        kp = r.keypoint_set(set_name)
        counts = {p: kp.parts.count(p) for p in dict.fromkeys(kp.parts)}
        typer.echo(f"  keypoint set {set_name}: {len(kp)} points ({', '.join(f'{k}: {v}' for k, v in counts.items())})")


@app.command("synth")
def synth(
    out: Path = typer.Argument(..., help="Output folder (re-running continues where it stopped)."),
    regime: str = typer.Option("full", help="full | partial | episode"),
    num: int = typer.Option(100, help="Number of frames (full, partial) or episodes (episode)."),
    frames: int = typer.Option(30, help="Frames per episode."),
    size: str = typer.Option("320x240", help="Image size WxH."),
    workers: int = typer.Option(2, help="Render processes."),
    seed: int = typer.Option(0, help="Random seed; the same seed gives the same data."),
    robot: str = typer.Option("panda", help="Robot name, spec .yaml or .urdf."),
    backgrounds: Optional[Path] = typer.Option(None, help="Folder of your own photos to use as backgrounds."),
    settings: Optional[Path] = typer.Option(None, help="YAML/JSON file overriding engine settings, e.g. {randomization: {lighting: {p_shadow: 0.0}}}."),
    preview: bool = typer.Option(False, help="Also write OUT/preview.png with keypoints and masks drawn."),
) -> None:
    """Generate domain-randomised synthetic training data or episodes with ground truth."""
    from ctrnetx.data.preview import write_preview
    from ctrnetx.data.synth_writer import SynthJob, config_from_options, generate
    from ctrnetx.overrides import apply_overrides, read_settings_file

    width, height = parse_size(size)
    cfg = config_from_options(regime, width, height, frames, str(backgrounds) if backgrounds else None)
    if settings:
        cfg = apply_overrides(cfg, read_settings_file(str(settings)), locked=("regime", "width", "height", "frames"))
    generate(SynthJob(str(out), num, seed, robot, workers), cfg)
    if regime == "episode":
        first = out / "episodes" / "episode_00000"
        typer.echo(f"dataset ready: {num} episodes in {out / 'episodes'} (calibrate one: ctrnetx calibrate {first} --out RESULT; all: ctrnetx evaluate {out} --out REPORT)")
    else:
        typer.echo(f"dataset ready: {out} (frames in {out / 'frames'}; train with ctrnetx train keypoints --data {out})")
    if preview:
        typer.echo(f"preview: {write_preview(str(out), str(out / 'preview.png'))}")


# CalibrationConfig fields that `ctrnetx calibrate` sets from its own options (refused in --settings)
CALIBRATE_OPTION_FIELDS = ("mode", "visibility", "confidence_threshold", "refine", "refine_steps", "outline", "outline_starts", "frame_without_tool_part", "outline_frame_track", "detect_zoom_below")


@app.command("calibrate")
def calibrate_cmd(
    episode: Path = typer.Argument(..., help="Episode folder (camera.json, joints.csv, images/)."),
    out: Path = typer.Option(..., help="Output folder for calibration.json and overlays."),
    mode: str = typer.Option("batch", help="batch (pool all frames, the paper's) or single (per frame, combined)."),
    model: Optional[Path] = typer.Option(None, help="Keypoint model .safetensors (default: the built-in one)."),
    visibility: str = typer.Option("builtin", help="builtin | none | clip:ADAPTERS (from `ctrnetx train visibility`)."),
    confidence: float = typer.Option(0.1, help="Minimum heatmap peak for a keypoint to be used."),
    overlays: int = typer.Option(12, help="Overlay PNGs to write (evenly spaced frames)."),
    video: bool = typer.Option(True, help="Write overlay.mp4 over all frames."),
    refine: bool = typer.Option(False, help="Refine the estimate by matching rendered silhouettes to the predicted masks (about 30 s per episode on 2 cores)."),
    refine_steps: int = typer.Option(100, min=1, help="Optimiser steps of --refine."),
    outline: bool = typer.Option(True, help="Align the robot's rendered outline with image edges after the keypoint PnP. batch: the episode pose on all configurations, from the better of several starts (about 20 s on 2 cores); single: each frame's pose on its own outline and keypoints together (about 0.2 s per frame on 2 cores)."),
    outline_starts: bool = typer.Option(True, help="batch: try copies of the keypoint estimate scaled in depth and turned across the view as starts for the outline alignment (about 8-20 s of it)."),
    zoom: bool = typer.Option(True, help="Detect again on a crop around a robot that spans less than 40 % of the image (a far camera), so that the network sees it at the size it was trained on; where the first pass finds no robot in most frames, search for it on tiles first."),
    tool_part_check: bool = typer.Option(True, help="single, with the outline: also solve each frame without the keypoints of the part the tool is mounted on (a foreign tool) and keep whichever pose puts more of its outline on image edges."),
    track: Optional[bool] = typer.Option(None, "--track/--no-track", help="single, with the outline: frames in time order; also fit each frame from the pose of the frame before it, then on a pass back from that of the frame after it (it wins where it fits the frame's outline better, or still fits it where the frame's own pose jumps away), and give frames without a PnP pose that pose where it fits their outline. --no-track: every frame on its own (as the paper's single-frame numbers). Default: CalibrationConfig.outline_frame_track."),
    adapt: bool = typer.Option(False, help="First self-train the keypoint model on this episode's own frames (pseudo-labels under the outline pose, where the detections agree with it or the rendered robot shows a keypoint, and the rendered robot's silhouette as mask target; synthetic frames mixed in; about 20 min for 300 frames on 2 cores, resumable in OUT/adapt), then calibrate with it. Pays off most in single mode."),
    adapt_steps: int = typer.Option(300, min=1, help="--adapt: optimiser steps in each of its 5 rounds."),
    settings: Optional[Path] = typer.Option(None, help="YAML/JSON file of further calibration settings (fields of ctrnetx.pipeline.calibrate.CalibrationConfig), e.g. {frame_doubtful_consensus_m: 0} for a camera that moves in single mode; calibration.json records them under settings."),
) -> None:
    """Estimate T_cam_base for one episode and write calibration.json plus overlays."""
    import dataclasses

    from ctrnetx.overrides import apply_overrides, read_settings_file
    from ctrnetx.pipeline.calibrate import CalibrationConfig, calibrate_episode

    cfg = CalibrationConfig(mode=mode, visibility=visibility, confidence_threshold=confidence, refine=refine, refine_steps=refine_steps, outline=outline, outline_starts=outline_starts, frame_without_tool_part=tool_part_check, detect_zoom_below=CalibrationConfig.detect_zoom_below if zoom else 0.0)
    if track is not None:
        cfg = dataclasses.replace(cfg, outline_frame_track=track)
    if settings:
        cfg = apply_overrides(cfg, read_settings_file(str(settings)), locked=CALIBRATE_OPTION_FIELDS)
    model_path = str(model) if model else None
    if adapt:
        adapted = _adapt_to_episode(episode, out / "adapt", model, adapt_steps)
        if adapted:
            if cfg.mode == "batch":  # single mode reports no episode 1-sigma
                cfg = _with_starting_sigma(episode, model_path, cfg)
            model_path = adapted
    res = calibrate_episode(str(episode), str(out), model_path, cfg, overlays=overlays, video=video)
    _print_calibration(res)
    hint = None if adapt else _adapt_hint(res)
    if hint:
        typer.echo(hint)
    if res.get("replaced_earlier_files"):
        typer.echo(f"{out} held an earlier calibration: its {res['replaced_earlier_files']} file(s) (calibration.json, overlays, video) were replaced")
    typer.echo(f"wrote {out / 'calibration.json'}")
    ov = res.get("overlays", {})
    if ov.get("pngs"):
        typer.echo(f"overlays: {len(ov['pngs'])} PNGs in {out / 'overlays'}" + (f", video: {ov['video']}" if ov.get("video") else ""))
    elif ov.get("skipped"):
        typer.echo(f"no overlays: {ov['skipped']}")


def _within_words(px: float | None) -> str:
    """' within N px' for the radius frame fits are judged in (px at 320 px width), '' for the final search radius."""
    return f" within {px:g} px" if px else ""


# share of synthetic frames in each batch of `calibrate --adapt`: the model is for this episode, so
# fewer are mixed in than `selftrain` mixes in for models meant to serve other episodes; on panda_1
# (a development choice) 7/8, 1/2 and 1/4 gave single-frame AUC 36.0, 41.0 and 46.9 in 3 rounds,
# 1/4 in 5 rounds 51.7 (docs/adapting.md)
ADAPT_SOURCE_FRACTION = 0.25
ADAPT_ROUNDS = 5
# weight of the labels taken from the robot rendered at the episode pose where the detector missed
# a keypoint (`PseudoLabelConfig.render_weight`); panda_1 (development): single-frame AUC 65.7
# without them, 76.2 with them, its close-ups 0 -> 50.9; held-out syn_shift/2 55.1 -> 55.9 (docs/adapting.md)
ADAPT_RENDER_WEIGHT = 1.0
# robot-mask targets of `calibrate --adapt` (`PseudoLabelConfig.mask_target`): the robot's
# silhouette at the episode pose instead of the teacher's masks; panda_1 (development): the
# adapted model's mask IoU 0.40 -> 0.78, single-frame AUC 76.2 -> 73.9; held-out syn_shift/2
# 55.9 -> 59.6 (docs/adapting.md)
ADAPT_MASK_TARGET = "rendered"
# frames drawn for training in proportion to 1 + this x the share of their labels at keypoints the
# model missed (`PseudoLabelConfig.hard_frame_gain`), so that the close-ups it gets wrong are seen
# more often. A gain of 3 on panda_1 (development), 5 rounds of 120 steps, seeds 0 and 1:
# single-frame AUC 70.8 and 72.3 -> 72.7 and 77.3, held-out syn_shift/2 66.7 -> 66.9, syn_ep/0
# 83.0 -> 83.6; but with the default 300 steps panda_1 73.0 and 76.1 -> 71.7 and 72.2, so it stays off
# (docs/adapting.md)
ADAPT_HARD_FRAME_GAIN = 0.0
# the adapted model is this share of the starting model's weights averaged with the self-trained
# one's (`PseudoLabelConfig.blend_start`). 0.5 on panda_1 (development), 300 steps, seeds 0 and 1:
# single-frame AUC 73.0 and 76.1 -> 78.9 and 76.4; held-out syn_shift/2 68.7 -> 70.2 (batch 39 ->
# 21 mm), syn_ep/0 82.5 -> 78.4 and (seed 1) 82.5 -> 79.8: it stays off (docs/adapting.md)
ADAPT_BLEND_START = 0.0


def _adapt_to_episode(episode: Path, run: Path, init: Optional[Path], steps: int = 300, source_frames: int = 1500) -> str | None:
    """`calibrate --adapt`: self-train `init` (None: the built-in model) on the episode into the
    run folder `run` (resumable; `ADAPT_ROUNDS` rounds of `steps`, `source_frames` synthetic frames mixed in).
    Returns the adapted model's path, or None (with a note) when the episode gave no
    pseudo-labels, so that calibration goes on with the starting model."""
    from ctrnetx.train.pseudo_labels import NoPseudoLabelsError, selftrain_episodes

    if not episode.is_dir():
        raise InputError(f"episode folder not found: {episode}")
    try:
        r = selftrain_episodes([str(episode)], str(run), str(init) if init else None, source_frames=source_frames, note=typer.echo,
                               progress=sys.stderr.isatty(), source_fraction=ADAPT_SOURCE_FRACTION, rounds=ADAPT_ROUNDS, steps_per_round=steps, render_weight=ADAPT_RENDER_WEIGHT,
                               mask_target=ADAPT_MASK_TARGET, hard_frame_gain=ADAPT_HARD_FRAME_GAIN, blend_start=ADAPT_BLEND_START)
    except NoPseudoLabelsError as e:
        typer.echo(f"adaptation skipped, calibrating with the starting model: {e}")
        return None
    typer.echo(f"adapted the keypoint model to this episode: {r['model']}")
    return r["model"]


def _with_starting_sigma(episode: Path, model_path: str | None, cfg):
    """`cfg` with its batch 1-sigma floor at the starting model's batch 1-sigma for the episode
    (`CalibrationConfig.sigma_floor_*`) and at how far the adapted pose moves from the starting
    model's (`sigma_reference_pose`): the adapted model's keypoints agree with the pose they were
    learnt from by construction, so only the starting model's evidence measures its error."""
    import dataclasses

    from ctrnetx.data.episode import load_episode, robot_ref_of
    from ctrnetx.models.store import load_model
    from ctrnetx.pipeline.calibrate import calibrate
    from ctrnetx.robot.spec import load_robot

    robot = load_robot(robot_ref_of(str(episode)))
    ep = load_episode(str(episode), robot.joint_names)
    cal = calibrate(ep, robot, load_model(model_path, robot.name), dataclasses.replace(cfg, mode="batch"), progress=False)
    unc = cal.summary.get("uncertainty", {})
    if cal.T_cam_base is None or "sigma_translation_m" not in unc:
        return cfg
    typer.echo(f"the starting model's batch 1-sigma for this episode, the floor of the adapted one's: {1000 * unc['sigma_translation_m']:.1f} mm / {unc['sigma_rotation_deg']:.2f} deg")
    return dataclasses.replace(cfg, sigma_floor_translation_m=unc["sigma_translation_m"], sigma_floor_rotation_deg=unc["sigma_rotation_deg"],
                               sigma_reference_pose=tuple(float(v) for v in cal.T_cam_base.reshape(-1)))


# single mode: suggest `--adapt` when at least this share of the frame poses is doubtful
ADAPT_HINT_DOUBTFUL_SHARE = 0.2


def _adapt_hint(res: dict) -> str | None:
    """A line suggesting `--adapt` for a single-mode result in which many frame poses are
    doubtful (`ADAPT_HINT_DOUBTFUL_SHARE`), else None."""
    v = res.get("frame_verdicts")
    if not v:
        return None
    n = v["usable"] + v["doubtful"]
    if n == 0 or v["doubtful"] / n < ADAPT_HINT_DOUBTFUL_SHARE:
        return None
    return (f"hint: {v['doubtful']} of {n} frame poses are doubtful; --adapt first self-trains the keypoint model on this episode's own frames "
            "(no labels needed, about 20 min for 300 frames on 2 cores), which most helps single frames (README: Adapting the model to your camera)")


def _start_words(start: dict) -> str:
    """Where an outline start came from (`outline.start_poses`, or single frames' poses), in words."""
    if start["start"].startswith("single frames"):
        own = "the frame's own fit (single mode's pose)" if start.get("judged_by_edges") else "single frames' poses combined"  # a photograph's, or several frames'
        return own + start["start"][len("single frames"):]  # and any turns climbed from it
    if "depth_scale" in start:
        return f"the keypoint estimate with its depth x{start['depth_scale']:g}"
    if "rotation_deg" in start:
        return f"the keypoint estimate turned {start['rotation_deg']:+g} deg about the camera's {start['axis']} axis"
    return f"the keypoint estimate ({start['start']})"


def _print_calibration(res: dict) -> None:
    T = res["T_cam_base"]
    typer.echo("T_cam_base =")
    for row in T:
        typer.echo("  [" + ", ".join(f"{v:+.5f}" for v in row) + "]")
    rep = res.get("reprojection_error_px", {})
    unc = res.get("uncertainty", {})
    typer.echo(
        f"frames used {res['frames_used']}/{res['frames_total']}, keypoints used {res['keypoints_used']}, "
        f"reprojection error {rep.get('mean', float('nan')):.2f} px (mean)"
    )
    if res.get("search_window"):
        x0, y0, cw, ch = res["search_window"]
        typer.echo(f"small robot: not found in the full frames; found by a search in the window x {x0}-{x0 + cw}, y {y0}-{y0 + ch} px (--no-zoom: one pass)")
    if res.get("frames_zoomed"):
        typer.echo(f"small robot: {res['frames_zoomed']} frame(s) detected again on a crop around it (--no-zoom: one pass)")
    if "outline" in res:
        o = res["outline"]
        chosen = next((r for r in o.get("starts", []) if r["chosen"]), None)
        if chosen is not None and chosen is not o["starts"][0]:
            ref = o["starts"][0]
            key = "edge_share_within_judge_px" if "edge_share_within_judge_px" in chosen else "edge_share"  # the share the starts were compared by
            typer.echo(f"outline: started from {_start_words(chosen)} (briefly aligned, {100 * chosen[key]:.0f} % of its outline on edges vs {100 * ref[key]:.0f} %, "
                       f"keypoint agreement {100 * chosen['keypoint_agreement']:.0f} % vs {100 * ref['keypoint_agreement']:.0f} %)")
        if o["kept"]:
            typer.echo(f"outline: {100 * o['edge_share_before']:.0f} % -> {100 * o['edge_share_after']:.0f} % of the rendered outline on image edges in {o['frames']} configurations; "
                       f"moved the keypoint estimate by {o['moved_translation_m'] * 1000:.1f} mm / {o['moved_rotation_deg']:.2f} deg ({o['seconds']:.1f} s)")
            if o.get("trusted_over_keypoints"):
                typer.echo(f"outline: used although its pose explains only {100 * o['keypoint_agreement_after']:.0f} % of the keypoints the estimate rests on "
                           f"(the keypoint estimate {100 * o['keypoint_agreement_before']:.0f} %): {100 * o['edge_share_within_keep_px_after']:.0f} % of it lies on image edges")
        elif o.get("contradicts_keypoints"):
            instead = "; the frame's own fit to its outline and keypoints is reported" if o.get("reported") == "frame fit" else ""
            typer.echo(f"outline: not used (its pose explains {100 * o['keypoint_agreement_after']:.0f} % of the keypoints the estimate rests on, the keypoint estimate {100 * o['keypoint_agreement_before']:.0f} %){instead}")
        else:
            typer.echo(f"outline: not used (the outline matched image edges no better than the keypoint estimate: {100 * o['edge_share_after']:.0f} % vs {100 * o['edge_share_before']:.0f} %)")
    if "frame_outline" in res:
        o = res["frame_outline"]
        typer.echo(f"outline: {o['frames_kept']} of {o['frames_with_pose']} frame poses refined on their own outline and keypoints "
                   f"(kept where at least {100 * o['min_edge_gain']:.0f} % more of the outline lies on edges{_within_words(o.get('judge_within_px'))}; {o['seconds']:.1f} s)")
        from ctrnetx.pipeline.outline import TRACKED_LABEL

        others = {k: n for k, n in o.get("chosen", {}).items() if k not in ("all keypoints", TRACKED_LABEL)}
        if others:
            typer.echo("outline: " + ", ".join(f"{n} frame poses rest on the keypoints {k}" for k, n in others.items()) + " (their outline lay better on edges than with all keypoints)")
        if "track" in o:
            t = o["track"]
            back = t.get("backward")
            back_wins = sum(src > i for i, src in zip(t["won_frames"], t.get("won_from", ())))
            ways = f" ({len(t['won_frames']) - back_wins} from the frame before, {back_wins} from the frame after on the way back)" if back else ""
            typer.echo(f"outline: {len(t['won_frames'])} of {o['frames_with_pose']} frame poses are the fit from the pose of the frame {'before or after' if back else 'before'}{ways}, "
                       f"{o.get('chosen', {}).get(TRACKED_LABEL, 0)} of them without a PnP pose of their own (frames in time order; --no-track: each frame on its own)")
    if "frame_verdicts" in res:
        v = res["frame_verdicts"]
        cues = "mean keypoint confidence and outline on edges" if v["edge_share_measured"] else "mean keypoint confidence (outline off)"
        carried = f", {v['carried_from_frame_before']} of the usable ones on a usable neighbour's pose and their own outline" if v.get("carried_from_frame_before") else ""
        typer.echo(f"frames: {v['usable']} usable, {v['doubtful']} doubtful ({cues}{carried}; per frame in calibration.json); the episode pose is the mean of the {res['combined_from']}")
    if "refine" in res:
        r = res["refine"]
        typer.echo(f"refinement: soft IoU {r.get('soft_iou_before', float('nan')):.3f} -> {r.get('soft_iou_after', float('nan')):.3f} on {r['frames']} frames in {r.get('seconds', 0):.1f} s")
    if "sigma_translation_m" in unc:
        source = {"outline": "outline fit, frame and link bootstraps", "floor": "the starting model's, which the adapted model learnt from",
                  "moved": "the starting model's plus how far the pose moved from the starting model's pose, which the adapted model learnt from"}.get(unc.get("sigma_source"), "frame and keypoint bootstraps, keypoint shrink")
        typer.echo(f"uncertainty (1 sigma): translation {unc['sigma_translation_m'] * 1000:.1f} mm, rotation {unc['sigma_rotation_deg']:.2f} deg "
                   f"({source}; keypoint pixel noise alone: {unc['std_translation_m'] * 1000:.1f} mm)")
    if "verdict" in res:
        typer.echo(f"verdict: {res['verdict']['label']} ({'; '.join(res['verdict']['reasons'])})")


@app.command("calibrate-all")
def calibrate_all_cmd(
    root: Path = typer.Argument(..., help="Folder holding many episodes (any depth)."),
    out: Path = typer.Option(..., help="Output folder: one calibration.json per episode and summary.csv."),
    mode: str = typer.Option("batch", help="batch or single."),
    model: Optional[Path] = typer.Option(None, help="Keypoint model (default: the built-in one)."),
    visibility: str = typer.Option("builtin", help="builtin | none | clip:ADAPTERS"),
    overlays: int = typer.Option(0, help="Overlay PNGs per episode."),
    strict: bool = typer.Option(False, help="Exit with status 1 when any episode got no pose (for scripts)."),
    engine: str = typer.Option("local", help="local (this process) or ray (one task per episode; pip install 'ctrnetx[ray]')."),
    address: Optional[str] = typer.Option(None, help="ray: join this cluster (e.g. auto or ray://HEAD:10001); without it a local Ray is started."),
    workers: Optional[int] = typer.Option(None, help="ray without --address: CPUs of the local Ray (default: all)."),
    threads: Optional[int] = typer.Option(None, help="CPU threads per episode (default: all locally, 1 per Ray task)."),
    outline: bool = typer.Option(True, help="Align the robot's rendered outline with image edges after the keypoint PnP (batch: the episode pose; single: each frame's pose)."),
    settings: Optional[Path] = typer.Option(None, help="YAML/JSON file of further calibration settings (CalibrationConfig fields), as for calibrate; a result made with other settings is calibrated again."),
) -> None:
    """Calibrate every episode under a folder; resumable, bad episodes are recorded, not fatal."""
    from ctrnetx.overrides import apply_overrides, read_settings_file
    from ctrnetx.pipeline.calibrate import CalibrationConfig
    from ctrnetx.pipeline.many import calibrate_all

    cfg = CalibrationConfig(mode=mode, visibility=visibility, outline=outline)
    if settings:
        cfg = apply_overrides(cfg, read_settings_file(str(settings)), locked=("mode", "visibility", "outline"))
    r = calibrate_all(str(root), str(out), cfg, str(model) if model else None, overlays, engine=engine, address=address, workers=workers, threads=threads)
    if r["skipped"]:
        typer.echo(f"{r['skipped']} episode(s) already calibrated with these settings and this model: kept")
    if r["redone"]:
        typer.echo(f"{r['redone']} earlier result(s) were made with other settings or another model and were calibrated again")
    typer.echo(f"{r['calibrated']}/{r['episodes']} episodes calibrated ({r['failed']} without a pose); summary: {r['summary']}")
    if strict and r["failed"]:
        typer.echo(f"--strict: {r['failed']} episode(s) failed; reasons in {r['summary']}", err=True)
        raise typer.Exit(1)


@app.command("audit")
def audit_cmd(
    root: Path = typer.Argument(..., help="Folder of episodes, some with dataset_extrinsics.json (from ctrnetx convert)."),
    out: Path = typer.Option(..., help="Report folder: audit.csv, report.md, pictures/."),
    results: Optional[Path] = typer.Option(None, help="A calibrate-all output to reuse (results with the same settings and model)."),
    model: Optional[Path] = typer.Option(None, help="Keypoint model (default: the built-in one)."),
    visibility: str = typer.Option("builtin", help="builtin | none | clip:ADAPTERS"),
    engine: str = typer.Option("local", help="local or ray (as in calibrate-all)."),
    address: Optional[str] = typer.Option(None, help="ray: join this cluster; without it a local Ray is started."),
    workers: Optional[int] = typer.Option(None, help="ray without --address: CPUs of the local Ray (default: all)."),
) -> None:
    """Compare each episode's dataset extrinsics with ours: agree / dataset suspect / ours suspect / undecided."""
    from ctrnetx.pipeline.audit import audit
    from ctrnetx.pipeline.calibrate import CalibrationConfig

    r = audit(str(root), str(out), CalibrationConfig(visibility=visibility), None, str(model) if model else None, str(results) if results else None, engine, address, workers)
    typer.echo(f"{r['episodes']} episode(s) audited: " + ", ".join(f"{n} {v}" for v, n in r["counts"].items() if n))
    typer.echo(f"table: {r['csv']}; report with pictures: {r['report']}")


@app.command("export")
def export_cmd(
    results: Path = typer.Argument(..., help="A calibrate-all (or calibrate) output folder."),
    format: str = typer.Option("json", "--format", help="json | csv | droid"),
    out: Path = typer.Option(..., help="File to write."),
    episodes: Optional[Path] = typer.Option(None, help="droid: the episodes folder, to name each camera as DROID does (from dataset_extrinsics.json)."),
) -> None:
    """Write the estimated extrinsics as a table (json, csv: T_cam_base and T_base_cam) or in DROID's convention."""
    from ctrnetx.pipeline.export import export_results

    r = export_results(str(results), format, str(out), str(episodes) if episodes else None)
    typer.echo(f"wrote {r['out']}: {r['episodes']} episode(s), {r['with_pose']} with a pose")


@app.command("evaluate")
def evaluate_cmd(
    data: Path = typer.Argument(..., help="Episode folder, or a folder of episodes, with ground_truth.json."),
    out: Path = typer.Option(..., help="Report folder."),
    mode: list[str] = typer.Option(["batch", "single"], help="batch and/or single (repeat the option)."),
    model: Optional[Path] = typer.Option(None, help="Keypoint model (default: the built-in one)."),
    keypoint_set: str = typer.Option("dream", help="Keypoints ADD is measured on."),
    visibility: str = typer.Option("builtin", help="builtin | none"),
) -> None:
    """Calibrate episodes with ground truth and report ADD, AUC, pose errors, plots and a gallery."""
    from ctrnetx.pipeline.evaluate import evaluate

    m = evaluate(str(data), str(out), list(mode), str(model) if model else None, keypoint_set, visibility)
    for name, s in m["modes"].items():
        typer.echo(f"{name:6s}: AUC {s['auc_add'] * 100:.1f}, mean ADD {s['mean_add_m'] * 1000:.1f} mm, median ADD {s['median_add_m'] * 1000:.1f} mm, a pose for {s['success_rate'] * 100:.0f}% of {s['frames']} frames (any error counts)")
    typer.echo(f"report: {m['report']}")


@app.command("convert")
def convert_cmd(
    src: Path = typer.Argument(..., help="Source folder."),
    format: str = typer.Option(..., "--format", help="dream | droid | ctrnetx-panda | folder"),
    out: Path = typer.Option(..., help="New episode folder."),
    robot: str = typer.Option("panda", help="Robot name, spec .yaml or .urdf."),
    intrinsics: Optional[Path] = typer.Option(None, help="droid: JSON with K, width, height of the camera."),
    camera: Optional[str] = typer.Option(None, help="droid: camera serial (MP4 name prefix)."),
    stride: int = typer.Option(1, help="droid: keep every N-th frame."),
    K: Optional[Path] = typer.Option(None, "--K", help="folder: text file with the 3x3 camera matrix."),
    units: str = typer.Option("auto", help="dream: keypoint location units (auto, m, cm)."),
) -> None:
    """Convert a DREAM directory, a raw DROID episode, a CtRNet-X Panda episode (info.json) or a plain folder into an episode."""
    from ctrnetx.data.loaders import convert
    from ctrnetx.robot import load_robot

    info = convert(str(src), format, str(out), load_robot(robot), intrinsics=str(intrinsics) if intrinsics else None, camera=camera, stride=stride, K=str(K) if K else None, units=units)
    typer.echo(f"wrote episode {out} ({info['frames']} frames" + (", with ground truth" if info.get("ground_truth") else "") + (", with the dataset's own extrinsics" if info.get("dataset_extrinsics") else "") + ")")
    if info.get("note"):
        typer.echo(f"note: {info['note']}")


@app.command("demo")
def demo_cmd(
    out: Path = typer.Option(Path("demo_out"), help="Output folder."),
    frames: int = typer.Option(60, help="Frames in the generated episode."),
    seed: int = typer.Option(7, help="Seed of the generated episode."),
    model: Optional[Path] = typer.Option(None, help="Keypoint model (default: the built-in one)."),
    view: str = typer.Option("full", help="full: the whole robot in view (what the built-in model handles best); partial: close cameras, parts leave the frame (harder)."),
) -> None:
    """Generate an episode, calibrate it with the built-in model, report the error."""
    from ctrnetx.pipeline.demo import run_demo

    r = run_demo(str(out), frames, seed, str(model) if model else None, view=view)
    _print_calibration(r["result"])
    e = r["errors"]
    typer.echo(f"episode: {r['episode']} ({r['frames']} frames, robot parts visible in {r['frames_with_robot']})")
    typer.echo(f"error against ground truth: ADD {e['add_m'] * 1000:.1f} mm, rotation {e['rotation_deg']:.2f} deg, translation {e['translation_m'] * 1000:.1f} mm")
    verdict = "good" if e["add_m"] < 0.02 else ("usable" if e["add_m"] < 0.05 else "poor: the estimate is off")
    typer.echo(f"accuracy against the ground truth: {verdict} (ADD under 20 mm is good, under 50 mm usable; accuracy per setting: README, Benchmarks)")
    ov = r["result"].get("overlays", {})
    typer.echo(f"overlays: {os.path.join(str(out), 'calibration', 'overlays')}" + (f", video: {ov['video']}" if ov.get("video") else ""))


@app.command("selftrain")
def selftrain_cmd(
    data: list[Path] = typer.Option(..., help="Unlabelled episode folder(s), or folders of episodes (repeat the option)."),
    out: Path = typer.Option(..., help="Run folder: config, checkpoint, model, metrics (re-run to resume)."),
    init: Optional[Path] = typer.Option(None, help="Starting keypoint model (default: the built-in one)."),
    method: str = typer.Option("labels", help="'labels': pseudo-labels checked by each episode's pose, learnt on augmented frames; 'silhouette': differentiable PnP and rendered silhouette against the predicted masks (CtRNet's scheme)."),
    steps: int = typer.Option(300, help="Optimiser steps (per round with --method labels)."),
    rounds: int = typer.Option(3, min=1, help="labels: label-and-train rounds; each round labels with the latest model."),
    source: Optional[list[Path]] = typer.Option(None, help="labels: labelled synthetic folder(s) from `ctrnetx synth` mixed into every batch, so the model does not forget (default: 1,500 full-view frames at the episodes' size, rendered once into OUT/source)."),
    source_fraction: float = typer.Option(0.875, help="labels: share of every batch from --source, in [0, 1)."),
    source_frames: int = typer.Option(1500, min=1, help="labels, without --source: how many synthetic frames to render into OUT/source."),
    max_episode_error: float = typer.Option(0.02, help="labels: episodes whose median reprojection error is above this fraction of the image diagonal give no labels."),
    max_outline_episode_error: float = typer.Option(0.04, help="labels: the same limit for episodes whose pose was refined on the robot's outline (the labels then rest on the outline; the keypoints' error is mostly the bias being removed)."),
    render_weight: float = typer.Option(0.0, min=0.0, help="labels: weight of labels for keypoints the model missed where the robot rendered at the episode's pose shows them; 0 = none."),
    mask_target: str = typer.Option("teacher", help="labels: robot-mask targets, 'teacher' (the starting model's masks) or 'rendered' (the robot's silhouette rendered at each episode's pose)."),
    hard_frame_gain: float = typer.Option(0.0, min=0.0, help="labels: draw frames for training with probability 1 + this x the share of their labels at keypoints the model missed; 0 = every frame alike."),
    blend_start: float = typer.Option(0.0, min=0.0, max=0.99, help="labels: the final model is this share of the starting model's weights averaged with the self-trained one's (which stays in OUT/model_selftrained.safetensors); 0 = the self-trained model."),
    lr: Optional[float] = typer.Option(None, help="Learning rate (default 5e-5, Adam(W))."),
    frames_per_step: int = typer.Option(4, help="silhouette: frames of one episode per step."),
    pseudo_label_weight: float = typer.Option(0.0, min=0.0, help="silhouette: weight of a heatmap loss towards keypoints at each episode's pose refined against the masks, with the part and mask heads held to the starting model; 0 = silhouette loss only."),
    masks: str = typer.Option("model", help="silhouette: robot masks to match, 'model' (the starting model's predictions), 'episode' (each episode's masks/<image stem>.png, e.g. from a segmentation tool; refused for episodes with ground truth) or 'episode-ground-truth' (synthetic episodes' true masks, an oracle experiment)."),
    seed: int = typer.Option(0, help="Random seed."),
) -> None:
    """Self-train the keypoint model on unlabelled episodes (images and joints) of your setup.
    Evaluate the result on other episodes."""
    from ctrnetx.data.episode import find_episodes

    episodes = [ep for d in data for ep in find_episodes(str(d))]
    if method == "labels":
        from ctrnetx.train.pseudo_labels import selftrain_episodes

        overrides = {"rounds": rounds, "steps_per_round": steps, "source_fraction": source_fraction, "seed": seed, "max_episode_error": max_episode_error, "max_outline_episode_error": max_outline_episode_error, "render_weight": render_weight, "mask_target": mask_target,
                     "hard_frame_gain": hard_frame_gain, "blend_start": blend_start}
        if lr is not None:
            overrides["lr"] = lr
        r = selftrain_episodes(episodes, str(out), str(init) if init else None, [str(x) for x in source or []], source_frames, note=typer.echo, progress=sys.stderr.isatty(), **overrides)
        for rec in r["rounds"]:
            typer.echo(f"round {rec['round'] + 1}: pseudo-labels from {rec['episodes_labelled']} of {r['episodes']} episodes ({rec['frames']} frames)")
    elif method == "silhouette":
        from ctrnetx.train.selftrain import SelfTrainConfig, selftrain

        cfg = SelfTrainConfig(
            episodes=episodes, out=str(out), init=str(init) if init else None, steps=steps, frames_per_step=frames_per_step, lr=lr if lr is not None else 5e-5, seed=seed,
            refine_first=pseudo_label_weight > 0, pseudo_label_weight=pseudo_label_weight, anchor_weight=1.0 if pseudo_label_weight > 0 else 0.0, mask_source=masks,
        )
        r = selftrain(cfg)
        last = r["last"]
        typer.echo(f"self-trained {r['steps']} steps on {r['episodes_used']} episodes ({r['episodes_skipped']} skipped: no first estimate)")
        if "soft_iou" in last:
            typer.echo(f"last step: silhouette soft IoU {last['soft_iou']:.3f}, reprojection {last['reprojection_px']:.2f} px")
    else:
        raise InputError(f"unknown self-training method '{method}': use labels or silhouette")
    typer.echo(f"model: {r['model']}  (evaluate it on episodes it was not trained on)")


train_app = typer.Typer(no_args_is_help=True, help="Train models: keypoints (synthetic pre-training), visibility (few-shot).")
app.add_typer(train_app, name="train")


@train_app.command("keypoints")
def train_keypoints_cmd(
    data: list[Path] = typer.Option(..., help="Synthetic dataset folder(s) from `ctrnetx synth` (repeat the option)."),
    out: Path = typer.Option(..., help="Run folder: config, checkpoints, metrics (re-run to resume)."),
    robot: str = typer.Option("panda", help="Robot name, spec .yaml or .urdf."),
    keypoint_set: str = typer.Option("ctrnetx", help="Keypoint set to learn."),
    steps: int = typer.Option(4000, help="Optimiser steps."),
    batch_size: int = typer.Option(8, help="Frames per step."),
    size: str = typer.Option("256x192", help="Network input size WxH."),
    lr: float = typer.Option(1.5e-3, help="Peak learning rate (cosine schedule)."),
    random_init: bool = typer.Option(False, help="Start from random weights instead of ImageNet."),
    init: Optional[str] = typer.Option(None, help="Start from this model (safetensors; 'default' = the shipped one); keypoints matched by name."),
    bf16: bool = typer.Option(False, help="bf16 autocast (faster only on CPUs with bf16 units)."),
    val_every: int = typer.Option(500, help="Validate every N steps."),
    seed: int = typer.Option(0, help="Random seed."),
    freeze_backbone: bool = typer.Option(False, help="Train the decoder and heads only; the backbone (weights and BatchNorm statistics) stays as initialised."),
    ema_decay: float = typer.Option(0.0, help="Also keep a moving average of the weights with this decay per step (0.999: about the last 1,000 steps), validated beside them; 0: none."),
    sigma_px: float = typer.Option(8.0, help="Width of the Gaussian heatmap targets in network input pixels (8: two heatmap cells); stored in the model, which decodes with it."),
) -> None:
    """Pre-train the keypoint network on synthetic frames (resumable)."""
    from ctrnetx.models.store import default_model_path
    from ctrnetx.train.keypoints import TrainKeypointsConfig, train_keypoints

    width, height = parse_size(size)
    cfg = TrainKeypointsConfig(
        data=[str(d) for d in data], out=str(out), robot=robot, keypoint_set=keypoint_set, steps=steps, batch_size=batch_size,
        input_width=width, input_height=height, lr=lr, pretrained=not random_init, bf16=bf16, val_every=val_every, seed=seed,
        init=str(default_model_path(robot)) if init == "default" else init, freeze_backbone=freeze_backbone, ema_decay=ema_decay,
        sigma_px=sigma_px,
    )
    metrics = train_keypoints(cfg)
    typer.echo(json.dumps(metrics, indent=1))
    typer.echo(f"model: {out / 'best.safetensors'}")


@train_app.command("visibility")
def train_visibility_cmd(
    clip: Path = typer.Option(..., help="Local CLIP checkpoint folder (save_pretrained layout, with tokenizer)."),
    out: Path = typer.Option(..., help="Folder for the trained adapters (or model) and thresholds."),
    data: Optional[list[Path]] = typer.Option(None, help="Synthetic dataset folder(s) with part labels."),
    labels: Optional[Path] = typer.Option(None, help="CSV image,part,visible for your own frames."),
    shots: int = typer.Option(16, help="Frames per part and class."),
    epochs: int = typer.Option(20, help="Passes over the shots."),
    robot: str = typer.Option("panda", help="Robot whose parts are classified."),
    method: str = typer.Option("lora", help="lora (CtRNet-X) | coop (prompt learning) | full (fine-tune all of CLIP)."),
    seed: int = typer.Option(0, help="Random seed."),
) -> None:
    """Few-shot train the CLIP part-visibility classifier (use with --visibility clip:OUT)."""
    from ctrnetx.robot import load_robot
    from ctrnetx.train.visibility import (
        frames_from_csv,
        frames_from_datasets,
        train_clip_visibility,
    )

    parts = list(load_robot(robot).part_names)
    if labels:
        frames = frames_from_csv(str(labels), parts)
    elif data:
        frames = frames_from_datasets([str(d) for d in data], parts)
    else:
        raise InputError("give --data (synthetic datasets) or --labels (a CSV of your frames)")
    info = train_clip_visibility(str(clip), frames, parts, str(out), shots, epochs, seed=seed, method=method)
    typer.echo(json.dumps(info, indent=1))
    typer.echo(f"adapters: {out}  (calibrate with --visibility clip:{out})")


bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks that print tables.")
app.add_typer(bench_app, name="bench")


@bench_app.command("visibility")
def bench_visibility_cmd(
    data: list[Path] = typer.Option(..., help="Synthetic dataset(s) to draw the shots from."),
    test: list[Path] = typer.Option(..., help="Held-out synthetic dataset(s) to score on."),
    shots: list[int] = typer.Option([0, 4, 8, 16, 32], help="Shot counts (repeat the option)."),
    seeds: int = typer.Option(3, help="Random draws of the shots."),
    model: Optional[Path] = typer.Option(None, help="Keypoint model for the builtin method."),
    clip: Optional[Path] = typer.Option(None, help="Local CLIP checkpoint; adds the CLIP rows (CoOp, full fine-tuning, LoRA)."),
    robot: str = typer.Option("panda", help="Robot whose parts are classified."),
) -> None:
    """Few-shot part-visibility accuracy per part: builtin head, CNN probe, CLIP CoOp / full / LoRA."""
    from ctrnetx.robot import load_robot
    from ctrnetx.train.visibility import frames_from_datasets
    from ctrnetx.train.visibility_bench import run_harness, summarize

    parts = list(load_robot(robot).part_names)
    rows = run_harness(frames_from_datasets([str(d) for d in data], parts), frames_from_datasets([str(d) for d in test], parts), parts, list(shots), seeds, str(model) if model else None, str(clip) if clip else None)
    typer.echo(summarize(rows, parts))
    if not clip:
        typer.echo("(the CLIP rows need --clip PATH: no pretrained CLIP weights ship with ctrnetx)")


@bench_app.command("pose")
def bench_pose_cmd(
    cache: Path = typer.Option(Path("bench_data"), help="Where the fixed-seed benchmark episodes are generated (once)."),
    episodes: int = typer.Option(6, help="Episodes per set."),
    frames: int = typer.Option(30, help="Frames per episode."),
    model: Optional[Path] = typer.Option(None, help="Keypoint model (default: the built-in one)."),
) -> None:
    """CtRNet-style vs CtRNet-X (single, batch) vs ours vs the oracle floor, one table."""
    from ctrnetx.pipeline.bench_pose import format_table, run_bench

    res = run_bench(str(cache), episodes, frames, str(model) if model else None)
    typer.echo(format_table(res["rows"]))


def parse_size(size: str) -> tuple[int, int]:
    """'WxH' -> (W, H); raises `InputError` otherwise."""
    try:
        w, h = (int(x) for x in size.lower().split("x"))
    except ValueError:
        raise InputError(f"size must look like 320x240, got '{size}'") from None
    if w < 32 or h < 32:
        raise InputError(f"size {size} is too small; use at least 32x32")
    return w, h


def main() -> None:
    """Console entry point: run the app, turning `InputError` into one line and exit code 2."""
    try:
        app()
    except InputError as e:
        typer.echo(f"error: {e}", err=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
