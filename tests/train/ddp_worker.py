"""One rank of the torchrun test: train, then write RUN/rank<r>.json with the summary.

python -m torch.distributed.run --standalone --nproc_per_node 2 tests/train/ddp_worker.py DATA RUN CONFIG [nan-on-rank-1]

With ``nan-on-rank-1`` the loss of rank 1 alone is NaN, and each rank writes the CpnError it stops with to
RUN/rank<r>.error instead.
"""
import json
import os
import sys
from pathlib import Path

from cpn_data.config import load_config
from cpn_data.errors import CpnError
from cpn_train import train as train_module

if __name__ == "__main__":
    data, run, config = (Path(a) for a in sys.argv[1:4])
    if sys.argv[4:] == ["nan-on-rank-1"]:
        rank, step_loss = int(os.environ["RANK"]), train_module.step_loss

        def nan_on_rank_1(*args, **kwargs):
            loss, logits = step_loss(*args, **kwargs)
            return (loss * float("nan") if rank == 1 else loss), logits

        train_module.step_loss = nan_on_rank_1
        try:
            train_module.train(load_config(config), data, run, device="cpu")
        except CpnError as exc:
            (run / f"rank{rank}.error").write_text(str(exc))
        sys.exit(0)
    summary = train_module.train(load_config(config), data, run, device="cpu")
    (run / f"rank{summary['rank']}.json").write_text(json.dumps(summary))
