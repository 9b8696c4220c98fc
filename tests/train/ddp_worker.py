"""One rank of the torchrun test: train, then write RUN/rank<r>.json with the summary.

python -m torch.distributed.run --standalone --nproc_per_node 2 tests/train/ddp_worker.py DATA RUN CONFIG
"""
import json
import sys
from pathlib import Path

from cpn_data.config import load_config
from cpn_train.train import train

if __name__ == "__main__":
    data, run, config = (Path(a) for a in sys.argv[1:4])
    summary = train(load_config(config), data, run, device="cpu")
    (run / f"rank{summary['rank']}.json").write_text(json.dumps(summary))
