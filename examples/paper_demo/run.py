"""The paper demo's entry point (the main job; ``scripts/demo.sh`` runs it).

    python examples/paper_demo/run.py [--out out/paper-demo] [--quick]

See :mod:`paper_demo.pipeline` for the stages.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # examples/: the paper_demo package

from paper_demo.pipeline import main  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(main())
