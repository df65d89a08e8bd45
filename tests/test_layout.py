"""The package's modules depend on each other in one direction only (see README, "Layout")."""

import ast
import pathlib

import ctrnetx

PKG = pathlib.Path(ctrnetx.__file__).parent

# module -> subpackages of ctrnetx it must not import
FORBIDDEN = {
    "geometry": {"robot", "render", "data", "codecs", "models", "pipeline", "train", "eval", "cli"},
    "robot": {"render", "data", "codecs", "models", "pipeline", "train", "eval", "cli"},
    "codecs": {"robot", "render", "data", "models", "pipeline", "train", "eval", "cli"},
    "render": {"data", "codecs", "models", "pipeline", "train", "eval", "cli"},
    "data": {"codecs", "models", "pipeline", "train", "eval", "cli"},
    "models": {"data", "render", "pipeline", "train", "eval", "cli"},
    "eval": {"models", "pipeline", "train", "cli"},  # pipeline uses eval, never the reverse
    "pipeline": {"train", "cli"},
    "train": {"cli"},
}


def _imports(path: pathlib.Path) -> set[str]:
    tree = ast.parse(path.read_text())
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("ctrnetx."):
            found.add(node.module.split(".")[1])
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("ctrnetx."):
                    found.add(a.name.split(".")[1])
    return found


def test_dependency_direction():
    violations = []
    for sub, forbidden in FORBIDDEN.items():
        folder = PKG / sub
        assert folder.is_dir(), f"missing subpackage {sub}"
        for f in folder.rglob("*.py"):
            bad = _imports(f) & forbidden
            if bad:
                violations.append(f"{f.relative_to(PKG)} imports {sorted(bad)}")
    assert not violations, "\n".join(violations)


def test_checker_sees_imports(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("from ctrnetx.models.net import X\nimport ctrnetx.train.loop\n")
    assert _imports(f) == {"models", "train"}
