"""The recorded ``/dgn/markers`` as an animated GIF: the live view, replayed (a frame every
N ticks, N chosen so a run gives at most ``MAX_FRAMES`` frames), with each swap and fault
written over the frame where it first shows. Drawn with matplotlib from the markers
themselves, so the animation is the drawing RViz and Foxglove showed."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

__all__ = ["MAX_FRAMES", "marker_frames", "draw_markers", "write_analysis_animation", "frame_tick"]

MAX_FRAMES = 40
_TICK = re.compile(r"^tick (\d+)\s+(\S+ v\d+)")


def frame_tick(markers) -> tuple[int, str] | None:
    """(tick, policy) from a MarkerArray's status text."""
    status = next((m for m in markers.markers if m.ns == "status"), None)
    found = _TICK.match(status.text) if status is not None else None
    return (int(found.group(1)), found.group(2)) if found else None


def marker_frames(marker_arrays: list) -> list:
    """One MarkerArray every N ticks over the run (the first one drawn at or after each)."""
    tagged = [(frame_tick(m), m) for m in marker_arrays]
    tagged = [(t[0], m) for t, m in tagged if t is not None]
    if not tagged:
        return []
    first, last = tagged[0][0], tagged[-1][0]
    every = max(1, -(-(last - first + 1) // MAX_FRAMES))
    frames, due = [], first
    for tick, m in tagged:
        if tick >= due:
            frames.append(m)
            due = tick + every
    return frames


def _xy(points) -> np.ndarray:
    return np.array([[p.x, p.y] for p in points], float).reshape(-1, 2)


def _rgb(colors) -> np.ndarray:
    return np.array([[c.r, c.g, c.b] for c in colors], float).reshape(-1, 3)


def draw_markers(ax, markers, note: str = "") -> None:
    """Routers, links, packets, labels and the status line of one MarkerArray."""
    from matplotlib.collections import LineCollection

    by = {m.ns: m for m in markers.markers if m.ns != "labels"}
    links = by.get("links")
    if links is not None and links.points:
        seg = _xy(links.points).reshape(-1, 2, 2)
        ax.add_collection(LineCollection(seg, colors=_rgb(links.colors)[::2], linewidths=2.5, zorder=1))
    for ns, size, z in (("routers", 120, 2), ("packets", 28, 3)):
        m = by.get(ns)
        if m is not None and m.points:
            xy = _xy(m.points)
            ax.scatter(xy[:, 0], xy[:, 1], s=size, c=_rgb(m.colors), zorder=z, edgecolors="none")
    for m in markers.markers:
        if m.ns == "labels":
            ax.text(m.pose.position.x, m.pose.position.y, m.text, fontsize=6, ha="center", va="center", color="white",
                    zorder=4)
    status = by.get("status")
    ax.set_title((status.text if status is not None else "") + (f"\n{note}" if note else ""), fontsize=8)
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.axis("off")


def write_analysis_animation(marker_arrays: list, out: Path, fps: int = 5) -> tuple[Path, int] | None:
    """A GIF of the run; (path, frames), or None when nothing was recorded on /dgn/markers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    frames = marker_frames(marker_arrays)
    if not frames:
        return None
    notes, prev = [], None
    for m in frames:  # what changed since the frame before: a swap, a cut or restored link, a router down or up
        state = (frame_tick(m)[1], _down(m, "links"), _down(m, "routers"))
        said = []
        if prev is not None:
            if state[0] != prev[0]:
                said.append(f"swap: {state[0]}")
            said += [f"link {k} down" for k in sorted(state[1] - prev[1])]
            said += [f"link {k} up" for k in sorted(prev[1] - state[1])]
            said += [f"router {k} down" for k in sorted(state[2] - prev[2])]
            said += [f"router {k} up" for k in sorted(prev[2] - state[2])]
        notes.append(", ".join(said))
        prev = state
    fig, ax = plt.subplots(figsize=(5, 4.5), dpi=64)

    def draw(i):
        ax.clear()
        draw_markers(ax, frames[i], notes[i])

    anim = FuncAnimation(fig, draw, frames=len(frames), interval=1000 / fps)
    out.parent.mkdir(parents=True, exist_ok=True)
    anim.save(out, writer=PillowWriter(fps=fps))
    plt.close(fig)
    return out, len(frames)


def _down(markers, ns: str) -> set[int]:
    """Indices drawn grey (down) in the routers or links list."""
    m = next((x for x in markers.markers if x.ns == ns), None)
    if m is None:
        return set()
    rgb = _rgb(m.colors)[:: 2 if ns == "links" else 1]
    from ..core.scene import DOWN_RGB

    return {int(i) for i in np.flatnonzero(np.all(np.isclose(rgb, DOWN_RGB, atol=1e-3), axis=1))}
