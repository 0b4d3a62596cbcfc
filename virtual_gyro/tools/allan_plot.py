"""Allan deviation plot of a calibration run, in the style of the paper's Figs. 3 and 5.

One panel per axis; every sensor's overlapping Allan deviation with its 95% χ² band (shaded)
and its fitted IEEE Std 952 model (line). Gyro in °/h on the top row, accelerometer in m/s² on
the bottom row. Matplotlib with the Agg backend, written atomically.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from virtual_gyro.atomic import atomic_path
from virtual_gyro.core.units import from_si


def plot_allan(cr, path: str | Path, accel: bool = True) -> None:
    """Write the plot of a :class:`~virtual_gyro.nodes.calibration_node.CalibrationRun`."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullLocator

    rows = 2 if accel else 1
    fig, axes = plt.subplots(rows, 3, figsize=(15, 4.6 * rows), squeeze=False, sharex=True)
    lims = [[[], [], []] for _ in range(rows)]
    cmap = plt.get_cmap('tab20' if len(cr.sensors) > 10 else 'tab10')
    for i, r in enumerate(cr.sensors):
        color = cmap(i % cmap.N)
        for row, fits, conv, unit in ((0, r.gyro_fits, lambda x: from_si(x, 'deg_per_h'), '°/h'),
                                      (1, r.accel_fits, lambda x: x, 'm/s²'))[:rows]:
            for a, f in enumerate(fits):
                ax = axes[row][a]
                tau = f.tau
                adev = conv(np.sqrt(f.avar))
                band = conv(np.sqrt(f.ci))
                ax.fill_between(tau, band[:, 0], band[:, 1], color=color, alpha=0.15, lw=0)
                ax.plot(tau, adev, '.', ms=3, color=color, label=r.calibration.name if a == 0 else None)
                ax.plot(tau, conv(np.sqrt(np.maximum(f.model(tau), 1e-300))), '-', lw=1.0, color=color)
                lims[row][a].extend([adev.min(), adev.max()])
                if i == 0:  # once per panel (text, not a title: no layout pass)
                    ax.text(0.97, 0.95, f'{"gyro" if row == 0 else "accel"} {"xyz"[a]}',
                            transform=ax.transAxes, ha='right', va='top', fontsize=11)
                    ax.set_ylabel(f'Allan deviation [{unit}]')
                    ax.grid(True, which='major', alpha=0.3)
    for row in range(rows):
        for a in range(3):
            ax = axes[row][a]
            ax.set_xscale('log')
            ax.set_yscale('log')
            # no minor ticks: matplotlib spends most of a plot's time creating them
            ax.xaxis.set_minor_locator(NullLocator())
            ax.yaxis.set_minor_locator(NullLocator())
            if lims[row][a]:  # the band's lower edge may reach 0: keep the axis on the data
                ax.set_ylim(min(lims[row][a]) / 3.0, max(lims[row][a]) * 3.0)
    for ax in axes[-1]:
        ax.set_xlabel('τ [s]')
    handles, labels = axes[0][0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc='upper center', bbox_to_anchor=(0.5, 0.965), ncol=min(len(labels), 8),
                   fontsize=8, frameon=False, markerscale=3)
    fig.suptitle('overlapping Allan deviation (dots, 95% χ² band) and the fitted IEEE Std 952 model (lines)',
                 y=0.995, fontsize=10)
    fig.subplots_adjust(left=0.06, right=0.99, bottom=0.08, top=0.9, wspace=0.22, hspace=0.18)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format='png')
    plt.close(fig)
