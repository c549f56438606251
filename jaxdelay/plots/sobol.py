"""The bar chart of Sobol' indices (a ``jaxdelay.study.sobol.SobolResult``); drawing only.

One panel per output, one pair of bars per factor: the first-order index S1 (the share of the output's
variance the factor explains alone) and the total index ST (alone and through every interaction), each with
its bootstrap interval. ST much larger than S1 means the factor acts through interactions.
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from jaxdelay.study.sobol import CONF_LEVEL

__all__ = ["plot_sobol"]

_COLORS = {"S1": "#1b9e77", "ST": "#7570b3"}
_LABELS = {"S1": "first order $S_1$", "ST": "total $S_T$"}


def plot_sobol(result, *, title: str | None = None, ax=None):
    """Bars of S1 and ST per factor, one panel per output with indices (constant outputs are named in the
    title, having none); returns ``(fig, axes)``.

    ``ax``: draw into these matplotlib axes instead of a new figure: one ``Axes`` per output with indices (a
    sequence, or one ``Axes`` when there is one output); the title then goes on the first of them rather than
    on the figure. Each panel's legend stays in its own axes.
    """
    outputs = list(result.indices)
    if ax is None:
        fig = Figure(
            figsize=(max(6.0, 1.1 * len(result.names) + 2.5), 3.2 * max(1, len(outputs)) + 0.6), layout="constrained"
        )
        axes = np.atleast_1d(fig.subplots(max(1, len(outputs)), 1, squeeze=False)[:, 0])
    else:
        axes = np.atleast_1d(np.asarray(ax, dtype=object))
        if axes.size != max(1, len(outputs)):
            raise ValueError(
                f"ax must be {max(1, len(outputs))} axes, one per output with indices {outputs}, got {axes.size}"
            )
        fig = axes[0].figure
    x = np.arange(len(result.names))
    width = 0.38
    for ax, out in zip(axes, outputs, strict=False):
        s = result.indices[out]
        for shift, key in ((-width / 2, "S1"), (width / 2, "ST")):
            ax.bar(
                x + shift,
                s[key],
                width,
                yerr=s[f"{key}_conf"],
                capsize=3,
                color=_COLORS[key],
                label=_LABELS[key],
                error_kw={"elinewidth": 1.0},
            )
        ax.axhline(0.0, color="0.3", linewidth=0.8)
        ax.set_xticks(x, result.names)
        ax.set_ylim(min(-0.05, ax.get_ylim()[0]), max(1.05, ax.get_ylim()[1]))
        ax.set_ylabel("index")
        ax.set_title(f"{out}: {result.outputs[out]} (mean {result.means[out]:.3g})", fontsize=9)
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
    if not outputs:
        axes[0].set_axis_off()
    head = title or (
        f"Sobol' indices, n = {result.n} base samples ({result.n_runs} runs), seed {result.seed}; "
        f"bars: {100 * CONF_LEVEL:g}% bootstrap intervals"
    )
    if result.constant:
        head += "\nconstant (no indices): " + ", ".join(f"{k} = {v:g}" for k, v in result.constant.items())
    if ax is None:
        fig.suptitle(head, fontsize=10)
    else:
        axes[0].set_title(head + "\n" + axes[0].get_title(), fontsize=8)
    return fig, axes
