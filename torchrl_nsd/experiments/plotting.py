"""Figures: the return curve of one run and Figure 1 panels (mean return with Student-t bands)."""
from __future__ import annotations

from pathlib import Path

__all__ = ["plot_run", "plot_figure1_panel", "plot_figure1"]

# Figure 1: PG-NSD-RL against the vanilla G(PO)MDP baseline
_STYLE = {"nsd_rl": ("PG-NSD-RL", "tab:blue"), "gpomdp": ("G(PO)MDP", "tab:orange")}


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


def plot_figure1_panel(ax, panel) -> None:
    """Draw one :class:`~torchrl_nsd.experiments.aggregate.Figure1Panel` on ``ax``: mean return
    per algorithm with its Student-t band, the onset i* (dashed) and the end of the transient
    i* + c (dash-dot)."""
    for alg, curve in panel.curves.items():
        name, color = _STYLE.get(alg, (alg, None))
        x = range(len(curve["mean"]))
        ax.plot(x, curve["mean"], lw=1.2, color=color, label=f"{name} ({curve['runs']} runs)")
        ax.fill_between(x, curve["lower"], curve["upper"], color=color, alpha=0.25, lw=0)
    ax.axvline(panel.onset, ls="--", color="k", lw=1)
    ax.axvline(panel.onset + panel.duration, ls="-.", color="k", lw=1)
    ax.set_title(panel.title, fontsize=9)
    ax.set_xlabel("iteration")
    ax.set_ylabel("average undiscounted return")
    ax.legend(loc="lower right", fontsize=7)


def plot_figure1(panels, out_dir: str | Path, level: float = 0.9) -> list[Path]:
    """Write Figure 1: ``figure1_<panel>_<scenario>.png`` per configuration and ``figure1.png``
    with every panel; returns the paths (the combined figure last)."""
    plt = _plt()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    note = f"mean over seeds, {level:.0%} Student-t confidence band"
    for panel in panels:
        fig, ax = plt.subplots(figsize=(6, 4))
        plot_figure1_panel(ax, panel)
        fig.text(0.01, 0.01, note, fontsize=7, color="grey")
        fig.tight_layout()
        path = out / f"figure1_{panel.panel}_{panel.scenario}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    if panels:
        cols = min(3, len(panels))
        rows = -(-len(panels) // cols)
        fig, axes = plt.subplots(rows, cols, figsize=(5.5 * cols, 3.8 * rows), squeeze=False)
        for ax, panel in zip(axes.flat, panels):
            plot_figure1_panel(ax, panel)
        for ax in list(axes.flat)[len(panels):]:
            ax.axis("off")
        fig.suptitle(f"Figure 1: {note}; dashed: onset i*, dash-dot: end of the transient i* + c", fontsize=10)
        fig.tight_layout()
        paths.append(out / "figure1.png")
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return paths
