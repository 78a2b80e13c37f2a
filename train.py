"""Train ParkingE2E: `python train.py ...` is the `jparking-train` command; its flags and the
whole of it are in jparking/train/cli.py.

    python train.py --config configs/X.yaml --workdir runs/NAME [--data DIR] [--set key=value ...]
"""

import sys

from jparking.train.cli import console_main

if __name__ == "__main__":
    sys.exit(console_main())
