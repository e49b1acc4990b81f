"""PNG figures (matplotlib, headless)."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from .common import CliError  # noqa: E402


def _save(fig, path: str) -> None:
    try:
        fig.savefig(path, dpi=110)
    except OSError as e:
        raise CliError(f"cannot write {path}: {e.strerror}", code=1) from None
    finally:
        plt.close(fig)


def table_figure(args, grid, path: str) -> None:
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for r0, row in zip(args.r0, grid):
        pts = [(r, c.t2, c.t4) for r, c in zip(args.r, row) if c.ok]
        if pts:
            rs, t2, t4 = zip(*pts)
            line, = ax.plot(rs, t2, "o-", label=f"t2, r0={r0:g}")
            ax.plot(rs, t4, "s--", color=line.get_color(), label=f"t4, r0={r0:g}")
    ax.set_xlabel("new set point r")
    ax.set_ylabel("switching time, s")
    ax.set_title(f"Switching times: Kp={args.Kp:g} T={args.T:g} b={args.b:g} d={args.d:g}")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    _save(fig, path)


def transient_figure(t, mv, pv, sp, path: str, title: str = "", marks=None,
                     pv_label: str = "c", mv_label: str = "m", extra=None,
                     pv_legend: str = "PV") -> None:
    """The paper's Figure 1: MV m(t) above, PV c(t) below with the set point, and
    vertical marks at t2, t4, t5.  ``extra`` adds (t, pv, label) comparison curves."""
    fig, (a1, a2) = plt.subplots(2, 1, sharex=True, figsize=(8, 6),
                                 gridspec_kw={"height_ratios": [1, 2]})
    a1.step(t, mv, where="post", color="tab:orange")
    a1.set_ylabel(mv_label)
    a2.plot(t, pv, color="tab:blue", label=pv_legend)
    for et, epv, label in extra or ():
        a2.plot(et, epv, lw=1, alpha=0.8, label=label)
    a2.step(t, sp, where="post", color="k", lw=0.8, ls="--", label="set point")
    a2.set_ylabel(pv_label)
    a2.set_xlabel("time from set-point change, s")
    shown = [(n, tm) for n, tm in (marks or {}).items() if tm is not None]
    for j, (name, tm) in enumerate(shown):
        for ax in (a1, a2):
            ax.axvline(tm, color="gray", lw=0.7, ls=":")
        # Staggered so that close marks (t4, t5 one dead time apart) stay legible.
        a2.annotate(name, (tm, 0.04 + 0.07 * j), xycoords=("data", "axes fraction"),
                    fontsize=8, ha="left", va="bottom", color="dimgray")
    a2.legend(fontsize=8)
    for ax in (a1, a2):
        ax.grid(True, alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    _save(fig, path)
