"""Write bmmplace/default.yaml and configs/default.yaml from the config schema (bmmplace.config.Config).

The schema is the one source of every key, default and comment; these two files are its
printed form.  ``tests/test_config.py`` fails when a committed file differs from the schema.

    python scripts/gen_default_config.py          # rewrite both files
    python scripts/gen_default_config.py --check  # exit 1 if either file is out of date
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bmmplace.config import default_yaml

ROOT = Path(__file__).resolve().parents[1]
TARGETS = (ROOT / "bmmplace" / "default.yaml", ROOT / "configs" / "default.yaml")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only report files that differ from the schema")
    args = ap.parse_args(argv)
    text = default_yaml()
    stale = [p for p in TARGETS if not p.exists() or p.read_text() != text]
    if args.check:
        for p in stale:
            print(f"{p.relative_to(ROOT)} differs from the schema (run scripts/gen_default_config.py)")
        return 1 if stale else 0
    for p in stale:
        p.write_text(text)
        print(f"wrote {p.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
