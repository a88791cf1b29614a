"""What every picture of the package shares: matplotlib's Agg backend (no display needed) and how a figure is
written."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def save_figure(fig, out: str | Path) -> Path:
    """Write ``fig`` to ``out`` (its folder made if missing), laid out tightly, and close it."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out
