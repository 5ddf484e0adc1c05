"""Hashes of the quick outputs: ``check all --quick`` and every experiment's ``--quick`` run.

A refactoring that must not change behaviour (issue 16) records these before and after;
equal hashes mean byte-identical outputs. Columns and files that measure wall time cannot be
reproduced byte for byte; they are listed by `VOLATILE` and hashed with those fields blanked
(everything else byte for byte).

    python tools/quick_hashes.py > before.txt   # then, after the change:
    python tools/quick_hashes.py > after.txt && diff before.txt after.txt
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path

EXPERIMENTS = ("sample-vs-error", "scaling", "tensor-games", "theorem3", "planner")

#: Keys (JSON) and CSV columns holding wall-clock seconds.
VOLATILE = re.compile(r"seconds|_s$|^time|elapsed|wall")


def _blank_json(obj: object) -> object:
    if isinstance(obj, dict):
        return {k: (None if VOLATILE.search(k) else _blank_json(v)) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_blank_json(v) for v in obj]
    return obj


def _blank_csv(text: str) -> str:
    lines = text.splitlines()
    if not lines:
        return text
    head = lines[0].split(",")
    drop = {i for i, name in enumerate(head) if VOLATILE.search(name)}
    return "\n".join(
        ",".join("" if i in drop else cell for i, cell in enumerate(line.split(",")))
        for line in lines
    )


def _digest(path: Path) -> str:
    data = path.read_bytes()
    if path.suffix == ".csv":
        data = _blank_csv(data.decode()).encode()
    elif path.suffix == ".json":
        data = json.dumps(_blank_json(json.loads(data)), sort_keys=True).encode()
    return hashlib.sha256(data).hexdigest()[:16]


def _run(args: list[str], cwd: Path) -> str:
    done = subprocess.run(
        [sys.executable, "-m", "tesseract_mb.cli", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        check=True,
    )
    return done.stdout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", nargs="*", help="check and/or experiment names (default: all)")
    args = ap.parse_args()
    names = args.only or ["check", *EXPERIMENTS]
    for name in names:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp)
            if name == "check":
                text = _run(["check", "all", "--quick", "--quiet", "--json"], out)
                print(f"check all --quick --json  {_digest_text(text)}")
                continue
            _run(["experiment", name, "--quick", "--quiet", "--in-process", "-o", "out"], out)
            for f in sorted((out / "out").rglob("*")):
                if f.is_file() and f.suffix != ".png":  # PNG: pixels of the SVG's drawing
                    print(f"experiment {name}: {f.relative_to(out / 'out')}  {_digest(f)}")


def _digest_text(text: str) -> str:
    return hashlib.sha256(
        json.dumps(_blank_json(json.loads(text)), sort_keys=True).encode()
    ).hexdigest()[:16]


if __name__ == "__main__":
    main()
