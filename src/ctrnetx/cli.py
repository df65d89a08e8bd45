"""The `ctrnetx` command line. Each command parses its options and calls one library function.

Errors in the user's input (`InputError`) print one line and exit with code 2.
"""

from __future__ import annotations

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


def main() -> None:
    """Console entry point: run the app, turning `InputError` into one line and exit code 2."""
    try:
        app()
    except InputError as e:
        typer.echo(f"error: {e}", err=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
