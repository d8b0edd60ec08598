"""`python -m perturbations.reference import PATH [--out DIR|FILE] [--no-text]`: import a LIBERO-Plus checkout;
`python -m perturbations.reference show [--table FILE]`: task counts of an imported table."""
from __future__ import annotations

import argparse
import sys

from perturbations.reference import importer, names, table


def _show(t: table.ReferenceTable) -> str:
    lines = [f"{t.path}: {len(t)} tasks from {t.source.get('path')} @ {t.source.get('commit') or 'unknown commit'}"]
    counts = t.counts("suite", "axis")
    axes = tuple(a for a in names.AXES if any(k[1] == a for k in counts))
    lines.append(f"{'suite':16s}" + "".join(f"{a:>11s}" for a in axes) + f"{'total':>8s}")
    for s in t.suites:
        row = [counts.get((s, a), 0) for a in axes]
        lines.append(f"{s:16s}" + "".join(f"{n:11d}" for n in row) + f"{sum(row):8d}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m perturbations.reference", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    imp = sub.add_parser("import", help="read a LIBERO-Plus checkout and write its task table")
    imp.add_argument("path", help="the checkout (git clone of https://github.com/sylvestf/LIBERO-plus)")
    imp.add_argument("--out", default=None,
                     help="a .json or .json.xz file, or a folder (default: the cache's libero_plus/)")
    imp.add_argument("--no-text", action="store_true", help="leave out the rewritten instructions")
    show = sub.add_parser("show", help="task counts of an imported table")
    show.add_argument("--table", default=None)
    args = ap.parse_args(argv)
    try:
        if args.cmd == "import":
            path = importer.import_checkout(args.path, args.out, with_text=not args.no_text)
            print(_show(table.load_table(path)))
        else:
            print(_show(table.load_table(args.table)))
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
