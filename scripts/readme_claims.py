"""Paste the claims table of a `hetero-h reproduce` run into README.md.

Usage: `python scripts/readme_claims.py [results/report.md]`. The table between the markers
`<!-- claims:start -->` and `<!-- claims:end -->` of README.md is replaced by the "Claims" table
of the report (claim of the report, measured here, holds?), with the report's provenance (code
commit, date, quick or full mode) above it, so the README never carries a number typed by hand.
"""

import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
START, END = "<!-- claims:start -->", "<!-- claims:end -->"


def claims_block(report: str) -> str:
    """The provenance bullets and the "## Claims" table of a report.md, as Markdown."""
    prov = [ln for ln in report.splitlines() if re.match(r"- (code|written|mode|total time):", ln)]
    m = re.search(r"^## Claims\n\n(.*?)(?=\n## |\Z)", report, flags=re.S | re.M)
    if m is None:
        raise ValueError("the report has no '## Claims' section (is it a `hetero-h reproduce` report.md?)")
    table = m.group(1).strip()
    return "\n".join(["Measured by `hetero-h reproduce` (pasted by `scripts/readme_claims.py`):", "", *prov, "",
                      table])


def paste(readme: str, block: str) -> str:
    """`readme` with the text between the claims markers replaced by `block`."""
    i, j = readme.find(START), readme.find(END)
    if i < 0 or j < i:
        raise ValueError(f"README.md needs the markers {START} and {END} (in that order)")
    return readme[: i + len(START)] + "\n" + block + "\n" + readme[j:]


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    report = Path(argv[0]) if argv else ROOT / "results" / "report.md"
    readme = ROOT / "README.md"
    readme.write_text(paste(readme.read_text(), claims_block(report.read_text())))
    print(f"pasted the claims of {report} into {readme}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
