"""BEV figures of planned trajectories for TensorBoard and reports."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from coirl.geometry import box_corners  # noqa: E402

COLOURS = {"il": "tab:blue", "rl": "tab:red", "const_vel": "tab:gray", "mean_cmd": "tab:olive"}


def bev_figure(batch: dict, plans: dict[str, torch.Tensor], index: int = 0, extent: float = 35.0):
    """Drivable area, agent boxes (now and future), expert and planned trajectories of sample ``index``.

    plans: name -> displacements ``[B, n, 2]``. Returns a matplotlib Figure.
    """
    fig, ax = plt.subplots(figsize=(5, 5), dpi=80)
    bev = batch["drivable_bev"][index].float().cpu().numpy()
    ax.imshow(bev, cmap="Greys", vmin=0, vmax=2.5, extent=(-50, 50, -50, 50), origin="upper")
    valid = batch["agent_valid"][index].cpu()
    boxes = batch["agent_boxes"][index][valid].cpu()
    if len(boxes):
        corners = box_corners(boxes[:, 0], boxes[:, 1], boxes[:, 4], boxes[:, 2], boxes[:, 3]).numpy()
        for c in corners:
            ax.fill(c[:, 0], c[:, 1], color="tab:orange", alpha=0.8)
        fut = batch["agent_fut_boxes"][index][valid].cpu()
        fmask = batch["agent_fut_masks"][index][valid].cpu() > 0
        for a in range(len(fut)):
            pts = fut[a][fmask[a]]
            if len(pts):
                ax.plot(pts[:, 0].numpy(), pts[:, 1].numpy(), color="tab:orange", lw=0.8, alpha=0.6)
    ego = np.array([[-0.925, -1.542], [0.925, -1.542], [0.925, 2.542], [-0.925, 2.542]])
    ax.fill(ego[:, 0], ego[:, 1], color="black")
    mask = batch["ego_fut_masks"][index].cpu() > 0
    expert = batch["ego_fut_trajs"][index].cpu().cumsum(0)[mask]
    ax.plot(np.r_[0, expert[:, 0]], np.r_[0, expert[:, 1]], "g-o", ms=3, label="expert")
    for name, p in plans.items():
        pos = p[index].detach().float().cpu().cumsum(0)
        ax.plot(np.r_[0, pos[:, 0]], np.r_[0, pos[:, 1]], "-o", ms=2, color=COLOURS.get(name), label=name)
    ax.set_xlim(-extent, extent)
    ax.set_ylim(-extent, extent)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, right)")
    ax.set_ylabel("y (m, forward)")
    title = batch.get("scene", [""])[index] if isinstance(batch.get("scene"), list) else ""
    ax.set_title(str(title), fontsize=8)
    ax.legend(fontsize=6, loc="lower right")
    fig.tight_layout()
    return fig
