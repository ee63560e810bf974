"""Figures: the return curve of one run and Figure 1 panels (mean return with Student-t bands)."""
from __future__ import annotations

from pathlib import Path

__all__ = ["plot_run"]


def _plt():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as err:  # pragma: no cover - matplotlib is in the [plot] extra
        raise ImportError("plotting needs matplotlib: pip install 'torchrl_nsd[plot]'") from err
    return plt


def plot_run(result, path: str | Path) -> Path:
    """Plot the mean undiscounted return per iteration with the onset i*, the end of the
    transient i* + c and the detections marked."""
    plt = _plt()
    cfg = result.config
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(range(len(result.returns)), result.returns, lw=1.2, label="mean undiscounted return")
    if cfg.get("drift", True):
        ax.axvline(cfg["drift_onset"], ls="--", color="k", label="onset i*")
        ax.axvline(cfg["drift_onset"] + cfg["drift_duration"], ls="-.", color="k", label="end of transient")
    if cfg.get("detector", False):
        ax.axvline(cfg["activation"], ls=":", color="grey", label="detector armed")
    for j, d in enumerate(result.detections):
        ax.axvline(d, color="tab:red", lw=1.5, label="detection" if j == 0 else None)
    ax.set_xlabel("iteration")
    ax.set_ylabel("return")
    ax.set_title(f"{cfg['env']}: e={cfg['drift_slope']}, c={cfg['drift_duration']}, i*={cfg['drift_onset']}")
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
