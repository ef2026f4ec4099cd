"""``dqjax sweep`` as a test subprocess (tests/test_distributed.py): the console script's
``dqjax.cli.entry``, with one test hook. With ``DQJAX_TEST_GATE=PATH`` the process writes
``PATH`` (its pid) when it is about to compute its second chunk and then waits, so that the test
can kill it in the middle of its share, after one chunk is on disk.

    python tests/sweep_processes.py sweep --trials 10 ... --coordinator 127.0.0.1:PORT ...
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path


def main() -> int:
    from dqjax import cli, sweep

    gate = os.environ.get("DQJAX_TEST_GATE")
    if gate:
        real = sweep.evaluate_chunk_rollout
        calls = [0]

        def evaluate(cfg, ctx, start, stop):
            calls[0] += 1
            if calls[0] == 2:
                Path(gate).write_text(str(os.getpid()))
                time.sleep(3600)  # killed here by the test
            return real(cfg, ctx, start, stop)

        sweep.evaluate_chunk_rollout = evaluate
    cli.setup_process()
    return cli.main(sys.argv[1:])


if __name__ == "__main__":
    sys.exit(main())
