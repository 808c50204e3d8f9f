"""Frames for ``render_mode="rgb_array"`` / ``"human"``: positions and virtual states."""

from __future__ import annotations

import numpy as np

from petic_env.envs.core import PeticCore

__all__ = ["render", "render_frame"]


def render_frame(core: PeticCore, index: int = 0, figure=None):  # noqa: ANN001, ANN201 - matplotlib objects
    """Draw env ``index`` of ``core``: x-y positions (left) and :math:`|y_i|` per agent (right).

    Returns ``(frame, figure)``: an ``(H, W, 3)`` uint8 array and the figure (reused when passed in).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = figure if figure is not None else Figure(figsize=(6.4, 3.2), dpi=80)
    if figure is None:
        FigureCanvasAgg(fig)
    fig.clear()
    ax_pos, ax_y = fig.subplots(1, 2)
    sc = core.scenario
    x = core.loop.x[index]  # (D,)
    n0 = sc.leader.dim
    h0 = n0 // 2
    ax_pos.scatter([x[0]], [x[1] if h0 > 1 else 0.0], marker="*", s=120, c="k", label="leader")
    off = n0
    y = core.loop.y[index]  # (N, m)
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown"]
    for i, f in enumerate(sc.followers):
        xi = x[off:off + f.dim]
        off += f.dim
        h = f.dim // 2
        ax_pos.scatter([xi[0]], [xi[1] if h > 1 else 0.0], s=40, c=colors[i % len(colors)],
                       marker="^" if f.kind == "uav" else "s", label=f.name)
    ax_pos.set_title(f"t = {core.loop.t[index]:.3f} s", fontsize=9)
    ax_pos.set_xlabel("x")
    ax_pos.set_ylabel("y")
    ax_pos.legend(fontsize=6, loc="best")
    norms = np.linalg.norm(y, axis=1)
    ax_y.bar(range(len(norms)), norms, color=[colors[i % len(colors)] for i in range(len(norms))])
    ax_y.set_xticks(range(len(norms)), sc.agent_names, fontsize=7)
    ax_y.set_title(r"$|y_i(t)|$", fontsize=9)
    fig.tight_layout()
    fig.canvas.draw()
    frame = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    return frame, fig


def render(env, fps: int):  # noqa: ANN001, ANN201 - an env with core, render_mode and _figure
    """The ``render()`` of the PETIC envs: a frame for ``rgb_array``, a window for ``human``."""
    if env.render_mode is None:
        import gymnasium

        gymnasium.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
        return None
    frame, env._figure = render_frame(env.core, 0, env._figure)
    if env.render_mode == "human":
        import matplotlib.pyplot as plt

        plt.figure("petic").clear()
        plt.imshow(frame)
        plt.axis("off")
        plt.pause(1.0 / fps)
        return None
    return frame
