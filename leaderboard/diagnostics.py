"""Plots of the training diagnostics algorithms report (AHP tier weights, lambda, ...).

The runner stores, per episode, the mean of every value an algorithm's
``update()`` returned. Here they are grouped into families by name, and each
leaderboard row with any of them gets one figure: a panel per family, each
series the mean over the row's seeds against episodes. A fixed entry's runs,
shown at every budget of a budget protocol, get one figure, not one per budget.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from leaderboard.aggregate import FIXED_MARK, LeaderboardRow, display_names, entry_label
from leaderboard.plots import pyplot

# (family title, regular expression over diagnostic names), in panel order.
FAMILIES = (
    ("AHP sampling weight W per tier", re.compile(r"^W_[A-D]$")),
    ("safety weight / multiplier lambda", re.compile(r"^lam$")),
    ("fraction of updates with lambda at its clip", re.compile(r"^lam_at_clip$")),
    ("criteria weights beta", re.compile(r"^beta[123]$")),
    ("tier sizes", re.compile(r"^size_[A-D]$")),
    ("TD-error EMA per tier", re.compile(r"^td_ema_[A-D]$")),
    ("temperature alpha", re.compile(r"^alpha$")),
    ("losses", re.compile(r"^(critic_loss|actor_loss|nav_critic_loss|safe_critic_loss)$")),
)


def seed_mean_series(row: LeaderboardRow) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """name -> (episodes 1-based, mean over the seeds that reported it at that episode)."""
    sums: dict[str, dict[int, list[float]]] = {}
    for score in row.runs:
        for name, points in score.diagnostics.items():
            per_episode = sums.setdefault(name, {})
            for episode, value in points:
                per_episode.setdefault(episode, []).append(value)
    series = {}
    for name, per_episode in sums.items():
        episodes = np.array(sorted(per_episode))
        series[name] = (episodes + 1, np.array([np.mean(per_episode[e]) for e in episodes]))
    return series


def diagnostic_plots(rows: list[LeaderboardRow], out_dir: Path) -> list[Path]:
    plt = pyplot()
    names = display_names(rows)
    paths = []
    fixed_done = set()
    for row in rows:
        if row.fixed:
            # The same runs at each budget: one figure, named by the entry alone.
            identity = (row.key.task, row.key.algorithm, row.key.variant, row.key.config_hash)
            if identity in fixed_done:
                continue
            fixed_done.add(identity)
            names[row.key] = entry_label(row.key) + FIXED_MARK
        series = seed_mean_series(row)
        panels = [
            (title, sorted(name for name in series if pattern.match(name)))
            for title, pattern in FAMILIES
        ]
        panels = [(title, members) for title, members in panels if members]
        if not panels:
            continue
        columns = min(3, len(panels))
        rows_of_panels = -(-len(panels) // columns)
        figure, axes = plt.subplots(
            rows_of_panels, columns, figsize=(5 * columns, 3.4 * rows_of_panels),
            constrained_layout=True, squeeze=False,
        )
        for axis, (title, members) in zip(axes.flat, panels):
            for name in members:
                episodes, values = series[name]
                axis.plot(episodes, values, label=name)
            axis.set_title(title, fontsize=10)
            axis.set_xlabel("episode")
            axis.grid(alpha=0.3)
            if len(members) > 1:
                axis.legend(fontsize=7)
        for axis in list(axes.flat)[len(panels):]:
            axis.set_visible(False)
        label = names[row.key]
        figure.suptitle(f"{row.key.task}: {label} diagnostics, mean over {len(row.runs)} seed(s)")
        safe_label = re.sub(r"[^A-Za-z0-9._-]+", "_", label).strip("_")  # "sac (fixed)": sac_fixed
        path = out_dir / f"diagnostics_{row.key.task}_{safe_label}.png"
        figure.savefig(path, dpi=100)
        plt.close(figure)
        paths.append(path)
    return paths
