"""A PNG of one episode at native rate: wrench, finger angles, pinch, servo commands, ERM levels."""

from __future__ import annotations

from pathlib import Path

from glovity.errors import require_package
from glovity.record.store import Dataset

FINGERS = ("index", "middle", "ring", "little")
ERMS = ("thumb", "index", "middle", "ring", "little")


def plot_episode(ds: Dataset, episode: int, out: str | Path) -> Path:
    require_package("matplotlib", "record", "dataset plot")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    native = ds.native(episode)
    rec = ds.episodes[episode]
    t0 = rec["t_start_s"]
    fig, axes = plt.subplots(5, 1, figsize=(11, 13), sharex=True)
    title = f"{ds.root_dir.name}  episode {episode}  task {rec.get('task')!r}  {rec['duration_s']:.1f} s"
    flags = [f["code"] + (f" {f['stream']}" if f.get("stream") else "") for f in rec["quality"]["flags"]]
    fig.suptitle(title + ("\nflags: " + ", ".join(flags) if flags else "\nno quality flags"), fontsize=10)

    def t(stream):
        return native[stream].t_s - t0

    def missing(ax, what):
        ax.text(0.5, 0.5, f"{what} not recorded", transform=ax.transAxes, ha="center", va="center", color="gray")

    ax = axes[0]
    if "ft" in native and native["ft"].n:
        w = native["ft"].values["wrench"]
        raw = native["ft"].values["wrench_raw"]
        for j, lab in enumerate(("Fx", "Fy", "Fz")):
            ax.plot(t("ft"), w[:, j], label=f"{lab} (compensated)")
            ax.plot(t("ft"), raw[:, j], ":", alpha=0.6, label=f"{lab} raw")
        ax2 = ax.twinx()
        for j, lab in enumerate(("Tx", "Ty", "Tz")):
            ax2.plot(t("ft"), w[:, 3 + j], "--", lw=0.8, label=lab)
        ax2.set_ylabel("torque N m")
        ax2.legend(loc="upper right", fontsize=7)
        ax.legend(loc="upper left", fontsize=7, ncol=3)
    else:
        missing(ax, "FT300 wrench")
    ax.set_ylabel("force N")
    ax.set_title("wrench (FT300, sensor frame)", fontsize=9)

    ax = axes[1]
    if "glove" in native and native["glove"].n:
        g = native["glove"].values
        for j, f in enumerate(FINGERS):
            ax.plot(t("glove"), g["bend_deg"][:, j], label=f)
        ax.plot(t("glove"), g["thumb_bend_deg"], label="thumb bend")
        ax.plot(t("glove"), g["thumb_rot_deg"], label="thumb rotation")
        ax.legend(loc="upper left", fontsize=7, ncol=3)
    else:
        missing(ax, "glove")
    ax.set_ylabel("deg")
    ax.set_title("finger angles (glove)", fontsize=9)

    ax = axes[2]
    if "glove" in native and native["glove"].n:
        ax.plot(t("glove"), native["glove"].values["pinch"], label="pinch level")
        ax.set_ylim(-0.05, 1.05)
        ax2 = ax.twinx()
        ax2.plot(t("glove"), native["glove"].values["hall_uv"] / 1e6, "C1", lw=0.8, label="Hall V")
        ax2.set_ylabel("Hall V")
        ax.legend(loc="upper left", fontsize=7)
        ax2.legend(loc="upper right", fontsize=7)
    else:
        missing(ax, "glove")
    ax.set_ylabel("0..1")
    ax.set_title("pinch (Hall)", fontsize=9)

    ax = axes[3]
    if "forearm_cmd" in native and native["forearm_cmd"].n:
        v = native["forearm_cmd"].values["goal_deg"]
        for j in range(v.shape[1]):
            ax.plot(t("forearm_cmd"), v[:, j], label=f"servo {j + 1}")
        ax.legend(loc="upper left", fontsize=7, ncol=4)
    else:
        missing(ax, "forearm servo commands")
    ax.set_ylabel("deg")
    ax.set_title("forearm servo commands (the wrench the operator felt)", fontsize=9)

    ax = axes[4]
    if "erm_cmd" in native and native["erm_cmd"].n:
        v = native["erm_cmd"].values["duty"]
        for j, e in enumerate(ERMS):
            ax.step(t("erm_cmd"), v[:, j], where="post", label=f"{e} sent")
    if "glove" in native and native["glove"].n:
        v = native["glove"].values["erm_applied"]
        for j in range(v.shape[1]):
            ax.plot(t("glove"), v[:, j], ":", color=f"C{j}", lw=0.8)
    if "erm_cmd" not in native and "glove" not in native:
        missing(ax, "ERM levels")
    else:
        ax.legend(loc="upper left", fontsize=7, ncol=5, title="dotted: applied by the glove", title_fontsize=7)
    ax.set_ylim(-0.05, 1.05)
    ax.set_ylabel("duty")
    ax.set_title("ERM levels (the finger forces the operator felt)", fontsize=9)
    ax.set_xlabel("time since the episode start, s")
    for a in axes:
        a.grid(alpha=0.3)
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    out = Path(out)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out
