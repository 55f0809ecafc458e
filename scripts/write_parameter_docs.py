"""Write the parameter tables of msg_conventions.md from the parameter tables in the code.

``python scripts/write_parameter_docs.py`` rewrites each node's block
(``ibvs_ilqg_ros/ibvs_ilqg_ros/tools/parameter_docs.py``); ``--check`` only reports whether the
file is up to date (exit 1 if not), as ``tests/test_parameter_table.py`` does.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ibvs_ilqg_ros.tools.parameter_docs import written

DOC = Path(__file__).resolve().parent.parent / 'msg_conventions.md'


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--check', action='store_true', help='only check; exit 1 when out of date')
    args = ap.parse_args()
    text = DOC.read_text()
    new = written(text)
    if args.check:
        print('up to date' if new == text else f'{DOC.name} is out of date')
        return 0 if new == text else 1
    DOC.write_text(new)
    print(f'wrote {DOC}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
