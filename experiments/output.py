"""Writing an experiment's results: results/NAME.json, and a figure results/NAME.png."""

from __future__ import annotations

import json
import os

RESULTS = os.path.join(os.path.dirname(__file__), "results")


def write_results(name: str, data, draw=None, dpi: int = 120) -> None:
    """``data`` to results/NAME.json; with ``draw(plt) -> figure``, the figure to results/NAME.png
    (skipped, with a message, where matplotlib is not installed)."""
    os.makedirs(RESULTS, exist_ok=True)
    with open(os.path.join(RESULTS, name + ".json"), "w") as f:
        json.dump(data, f, indent=1)
    if draw is None:
        return
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no figure (pip install -e '.[experiments]')")
        return
    fig = draw(plt)
    fig.tight_layout()
    fig.savefig(os.path.join(RESULTS, name + ".png"), dpi=dpi)
    plt.close(fig)
