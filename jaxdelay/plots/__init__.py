"""Figures: the paper's Figs. 2-7 (``jaxdelay.plots.paper``), a sweep's summaries (``jaxdelay.plots.sweep``), a
paired comparison of variants (``jaxdelay.plots.compare``) and
Sobol' indices (``jaxdelay.plots.sobol``).

Drawing only: every function returns ``(fig, axes)`` of a fresh ``matplotlib.figure.Figure`` and takes its
numbers from the layers below (trajectories, ``jaxdelay.study.summary``).
"""

from jaxdelay.plots.compare import plot_comparison
from jaxdelay.plots.paper import plot_eta, plot_inputs, plot_states, save, settings_title, transient_window
from jaxdelay.plots.sobol import plot_sobol
from jaxdelay.plots.sweep import HEATMAP_VALUES, plot_grid_heatmap, plot_outcome_rates

__all__ = [
    "HEATMAP_VALUES",
    "plot_comparison",
    "plot_eta",
    "plot_grid_heatmap",
    "plot_inputs",
    "plot_outcome_rates",
    "plot_sobol",
    "plot_states",
    "save",
    "settings_title",
    "transient_window",
]
