"""Write results/README.md: one row per results file, with the provenance its "meta" records.

Reads every results/**/*.json. Each must hold a "meta" object with the command, commit, machine
(or device) and date of the run that made it, and may add a short "what"; a file without one is
refused (exit 2), so that every number under results/ says where it came from. Standard library
only: it imports nothing of the project.

usage: python scripts/results_page.py [RESULTS_DIR]      (default: the repository's results/)
"""

import json
import re
import sys
from pathlib import Path

HEADER = """# Results

Every results file (`results/**/*.json`) with the run that made it, from its `meta`: the command,
the commit of the code, the machine (or device) and the date. The `.md` and `.png` files beside a
json come from the same run. Written by `python scripts/results_page.py`; what the numbers show:
[docs/results.md](../docs/results.md).

| file | what | command | commit | machine | date |
|---|---|---|---|---|---|
"""


def fail(message: str) -> None:
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def cell(value) -> str:
    """One table cell: text on one line, pipes escaped, full commit hashes cut to 7 digits."""
    text = "–" if value in (None, "") else " ".join(str(value).split())
    text = re.sub(r"\b([0-9a-f]{7})[0-9a-f]{33}\b", r"\1", text)
    return text.replace("|", "\\|")


def row(root: Path, path: Path) -> str:
    try:
        meta = json.loads(path.read_text()).get("meta")
    except (OSError, ValueError, AttributeError) as e:
        fail(f"{path} is not a readable JSON object ({e})")
    if not isinstance(meta, dict):
        fail(f'{path} has no "meta" object (command, commit, machine, date)')
    rel = path.relative_to(root).as_posix()
    machine = meta.get("machine", meta.get("device"))
    command = cell(meta.get("command"))
    cells = [f"[`{rel}`]({rel})", cell(meta.get("what", path.name)),
             command if command == "–" else f"`{command}`",
             cell(meta.get("commit")), cell(machine), cell(meta.get("date"))]
    return "| " + " | ".join(cells) + " |\n"


def main(argv: list) -> None:
    if len(argv) > 1 or (argv and argv[0].startswith("-")):
        fail(__doc__.strip().splitlines()[-1])
    root = Path(argv[0]) if argv else Path(__file__).resolve().parents[1] / "results"
    files = sorted(root.rglob("*.json"))
    if not files:
        fail(f"no .json files under {root}")
    page = HEADER + "".join(row(root, p) for p in files)
    out = root / "README.md"
    out.write_text(page)
    print(f"wrote {out}: {len(files)} results files")


if __name__ == "__main__":
    main(sys.argv[1:])
