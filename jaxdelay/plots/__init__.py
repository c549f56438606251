"""Figures: the paper's Figs. 2-7 (``jaxdelay.plots.paper``), a sweep's summaries (``jaxdelay.plots.sweep``), a
paired comparison of variants (``jaxdelay.plots.compare``),
Sobol' indices (``jaxdelay.plots.sobol``) and a study without a grid: settling-time CDFs, failure rate and settling
time against a sampled parameter, a failure map over two (``jaxdelay.plots.study``).

Drawing only: every function returns ``(fig, axes)`` of a fresh ``matplotlib.figure.Figure`` and takes its
numbers from the layers below (trajectories, ``jaxdelay.study.summary``, ``jaxdelay.study.profiles``). Those of
a study take ``ax=`` (axes of one's own figure), and their legends then stay inside those axes.
"""

from jaxdelay.plots.compare import plot_comparison
from jaxdelay.plots.paper import plot_eta, plot_inputs, plot_states, save, settings_title, transient_window
from jaxdelay.plots.sobol import plot_sobol
from jaxdelay.plots.study import plot_failure_by, plot_failure_map, plot_settling_by, plot_settling_cdf
from jaxdelay.plots.sweep import HEATMAP_VALUES, plot_grid_heatmap, plot_outcome_rates

__all__ = [
    "HEATMAP_VALUES",
    "plot_comparison",
    "plot_eta",
    "plot_failure_by",
    "plot_failure_map",
    "plot_grid_heatmap",
    "plot_inputs",
    "plot_outcome_rates",
    "plot_settling_by",
    "plot_settling_cdf",
    "plot_sobol",
    "plot_states",
    "save",
    "settings_title",
    "transient_window",
]
