"""Train (or resume training) the embedded default model; see ``stomax.embedded.train``.

    nohup nice -n 10 python benchmarks/train_embedded.py --out /work/runs/embedded \
        > train_embedded.log 2>&1 &
    python -m stomax.embedded.export --run /work/runs/embedded     # ship the EMA weights
"""
import sys

from stomax.embedded.train import main

if __name__ == "__main__":
    sys.exit(main())
