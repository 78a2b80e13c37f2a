"""Evaluate a trained run or the expert in closed loop: `python evaluate.py ...` is the
`jparking-evaluate` command; its flags and the whole of it are in jparking/eval/cli.py.

    python evaluate.py --workdir runs/NAME --out runs/NAME/eval
"""

import sys

from jparking.eval.cli import console_main

if __name__ == "__main__":
    sys.exit(console_main())
