"""Bad input: params files a node must refuse at start with one line on stderr."""

from __future__ import annotations

import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from pam_hybrid_testing.cluster import (
    MODULES,
    NODE_NAMES,
)
from pam_hybrid_testing.ros_harness import (
    REPO,
    START_TIMEOUT,
    ros_env,
)


def _yaml_section(node_key: str, dotted: str, raw: str) -> str:
    """A params file setting ``dotted`` to the raw YAML token ``raw`` under ``node_key``."""
    parts = dotted.split(".")
    lines = [f"{node_key}:", "  ros__parameters:"]
    for depth, part in enumerate(parts[:-1]):
        lines.append("    " + "  " * depth + f"{part}:")
    lines.append("    " + "  " * (len(parts) - 1) + f"{parts[-1]}: {raw}")
    return "\n".join(lines) + "\n"


_FILE_PARAMS = {  # node: (a positive number, another number, a string)
    "plant": ("command_timeout", "mismatch.inertia_scale", "model.force_model"),
    "planner": ("task.horizon", "solver.tolerance", "task.mode"),
    "monitor": ("end_margin", "pre_roll", "record_dir"),
}


def bad_file_cases(name: str) -> list[tuple[str, str | None, str]]:
    """(class, file text or None for a missing file, what the error must name)."""
    node = NODE_NAMES[name]
    num, other, text = _FILE_PARAMS[name]
    cases = [
        ("wrong type", _yaml_section(node, num, "three"), num),
        ("NaN", _yaml_section(node, num, ".nan"), num),
        ("+inf", _yaml_section(node, other, ".inf"), other),
        ("-inf", _yaml_section(node, num, "-.inf"), num),
        ("huge", _yaml_section(node, num, "1.0e+400"), num),
        ("negative", _yaml_section(node, num, "-1.0"), num),
        ("empty string", _yaml_section(node, text, "''"), text),
        ("null", _yaml_section(node, other, "null"), other),
        ("empty list", _yaml_section("/**", "model.force_low_coeffs", "[]"),
         "model.force_low_coeffs"),
        ("inconsistent pair", _yaml_section("/**", "model.theta_upper", "-1.0"),
         "model.theta_upper"),
        ("unknown parameter", _yaml_section(node, num + "_typo", "1.0"), num + "_typo"),
        ("malformed YAML", f"{node}:\n  ros__parameters: [\n", "not valid YAML"),
        ("missing file", None, "cannot read params file"),
    ]
    if name == "planner":
        cases.append(("via time after horizon", _yaml_section(node, "task.via_time", "3.5"),
                      "task.via_time"))
    return cases


def run_bad_params_file(name: str, label: str, text: str | None, needle: str,
                        folder: Path) -> dict[str, Any]:
    """Start node ``name`` with the repo's params file and then the bad one; it must exit
    non-zero with one line on stderr that names the problem, and no traceback."""
    folder.mkdir(parents=True, exist_ok=True)
    words = label.lower().replace("+", "plus ").replace("-", "minus ")
    path = folder / f"{name}_{re.sub(r'[^a-z0-9]+', '_', words)}.yaml"
    if text is None:
        path.unlink(missing_ok=True)
    else:
        path.write_text(text)
    cmd = [sys.executable, "-m", MODULES[name], "--ros-args", "--params-file",
           str(REPO / "config" / "pam_hybrid.yaml"), "--params-file", str(path)]
    try:
        done = subprocess.run(cmd, cwd=REPO, env=ros_env(), stdin=subprocess.DEVNULL,
                              capture_output=True, text=True, timeout=START_TIMEOUT)
    except subprocess.TimeoutExpired:
        return {"node": name, "case": label, "ok": False,
                "why": "still running: the bad value was not noticed"}
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    problems = []
    if done.returncode == 0:
        problems.append("exit code 0")
    if len(lines) != 1:
        problems.append(f"{len(lines)} stderr lines")
    if "Traceback" in done.stderr + done.stdout:
        problems.append("a traceback")
    if lines and (needle not in lines[0] or ": error: " not in lines[0]):
        problems.append(f"the line does not name {needle!r}")
    return {"node": name, "case": label, "ok": not problems, "exit": done.returncode,
            "line": lines[0] if lines else "", "why": "; ".join(problems)}


def params_file_errors(folder: Path, cases: list[tuple[str, str, str | None, str]],
                       workers: int = 3) -> list[dict[str, Any]]:
    """Run ``(node, class, text, needle)`` cases, ``workers`` processes at a time."""
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(lambda c: run_bad_params_file(c[0], c[1], c[2], c[3], folder),
                             cases))

