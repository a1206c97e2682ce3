"""PNG gallery of rendered standard views, for eyeballing the renderer and for documentation.

``render_gallery(subject, out_dir)`` writes, for the CCA transverse, bifurcation transverse,
ICA longitudinal, ECA longitudinal and jugular-vein views (the vein at low and at high probe
force), the B-mode image next to its tissue-label overlay (colours from ``TISSUE_PROPS``, with a
legend), a top view of the vessel tree (patient x-y plane, centrelines and radii) with the
probe footprints of those views, and one contact sheet with everything.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only; never needs a display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Patch, Polygon  # noqa: E402

from .probe import ProbeSpec  # noqa: E402
from .renderer import Frame, UltrasoundRenderer  # noqa: E402

__all__ = ["GalleryView", "GALLERY_VIEWS", "bifurcation_two_lumens_pose", "label_overlay", "render_gallery",
           "draw_section_sketch", "section_structures"]


@dataclass(frozen=True)
class GalleryView:
    """One gallery panel: a named standard view rendered with a given probe force."""

    key: str  # file stem
    title: str
    view: str  # key of ultrahit.anatomy.standard_views, or "bifurcation_two_lumens"
    force_n: float


GALLERY_VIEWS: tuple[GalleryView, ...] = (
    GalleryView("cca_transverse", "CCA, transverse", "cca_transverse", 3.0),
    GalleryView("bifurcation_transverse", "Bifurcation, transverse (ICA + ECA)", "bifurcation_two_lumens", 3.0),
    GalleryView("ica_longitudinal", "ICA, longitudinal", "ica_longitudinal", 3.0),
    GalleryView("eca_longitudinal", "ECA, longitudinal", "eca_longitudinal", 3.0),
    GalleryView("ijv_low_force", "Jugular vein, 1 N (open)", "ijv_transverse", 1.0),
    GalleryView("ijv_high_force", "Jugular vein, 8 N (compressed)", "ijv_transverse", 8.0),
)

_VESSEL_COLOURS = {"CCA": "tab:red", "ICA": "tab:orange", "ECA": "tab:purple", "IJV": "tab:blue"}


def bifurcation_two_lumens_pose(anat: Any, clearance_m: float = 1.0e-3) -> np.ndarray:
    """Transverse pose just above the bifurcation where ICA and ECA show as two lumens.

    The standard ``bifurcation_transverse`` view sits 2 mm above the flow divider, where the
    branches still share the bulb; a sonographer shows the bifurcation a few millimetres higher,
    where the two lumens have separated by ``clearance_m`` beyond their walls.
    """
    from ultrahit.anatomy import transverse_view

    ica, eca = anat.vessels["ICA"], anat.vessels["ECA"]
    for s in np.arange(2e-3, 25e-3, 0.5e-3):
        gap = np.linalg.norm(ica.point_at(s) - eca.point_at(s))
        need = ica.radius_at(s) + eca.radius_at(s) + ica.wall + eca.wall + clearance_m
        if gap >= need:
            return transverse_view(anat, 0.5 * (ica.point_at(s) + eca.point_at(s)))
    raise ValueError("ICA and ECA never separate within 25 mm of the bifurcation for this subject")


def label_overlay(frame: Frame, tissue_props: Any, alpha: float = 0.55) -> np.ndarray:
    """RGB ``(H, W, 3)`` uint8: the B-mode image with each pixel tinted by its tissue colour."""
    palette = np.zeros((256, 3), dtype=np.float32)
    for tissue, props in tissue_props.items():
        palette[int(tissue)] = props.color
    grey = frame.image.astype(np.float32)[..., None]
    colour = palette[frame.labels]
    return np.clip((1.0 - alpha) * grey + alpha * colour, 0, 255).astype(np.uint8)


def _legend_handles(labels: np.ndarray, tissue_props: Any) -> list[Patch]:
    present = set(np.unique(labels).tolist())
    return [
        Patch(color=np.asarray(props.color) / 255.0, label=props.name)
        for tissue, props in tissue_props.items()
        if int(tissue) in present
    ]


def _draw_view(ax_img: Any, ax_lab: Any, frame: Frame, title: str, probe: ProbeSpec, tissue_props: Any) -> None:
    half = probe.footprint_mm / 2.0
    extent = (-half, half, probe.depth_mm, 0.0)
    ax_img.imshow(frame.image, cmap="gray", vmin=0, vmax=255, extent=extent, aspect="equal")
    ax_img.set_title(f"{title}\ncontact {frame.contact_fraction:.0%}, force {frame.force_n:.1f} N", fontsize=9)
    ax_lab.imshow(label_overlay(frame, tissue_props), extent=extent, aspect="equal")
    ax_lab.set_title(f"labels (IJV compression {frame.ijv_compression:.2f})", fontsize=9)
    ax_lab.legend(handles=_legend_handles(frame.labels, tissue_props), fontsize=6, loc="lower right",
                  framealpha=0.75, handlelength=1.0)
    for ax in (ax_img, ax_lab):
        ax.set_xlabel("lateral y (mm)", fontsize=8)
        ax.set_ylabel("depth z (mm)", fontsize=8)
        ax.tick_params(labelsize=7)


# Names of the structures in a textbook axial section, by tissue label. Muscle and bone are
# split into their parts by connected components (see ``section_structures``).
_SECTION_NAMES = {"AIR": "trachea", "THYROID": "thyroid lobe", "CCA": "CCA", "ICA": "ICA", "ECA": "ECA",
                  "IJV": "IJV", "FAT": "subcut. fat"}


def section_structures(labels: np.ndarray, ys: np.ndarray, zs: np.ndarray) -> list[tuple[str, float, float]]:
    """Named structures of an axial label slice ``labels[i, j]`` at patient ``(ys[i], zs[j])``
    (m): ``(name, y, z)`` at each structure's centre. The largest muscle is the SCM, others
    strap muscles; the bone nearest the midline is the vertebral body, others transverse
    processes."""
    from scipy import ndimage

    from ultrahit.anatomy import Tissue

    out: list[tuple[str, float, float]] = []
    Y, Z = np.meshgrid(ys, zs, indexing="ij")
    min_px = 12
    for t in Tissue:
        if t.name not in _SECTION_NAMES and t not in (Tissue.MUSCLE, Tissue.BONE):
            continue
        comp, n = ndimage.label(labels == t)
        if n == 0:
            continue
        sizes = ndimage.sum(np.ones_like(comp), comp, index=np.arange(1, n + 1))
        order = np.argsort(sizes)[::-1]
        parts = []
        for k in order:
            if sizes[k] < min_px:
                continue
            m = comp == k + 1
            # The anchor is the component's pixel nearest its centroid (inside curved shapes).
            cy, cz = Y[m].mean(), Z[m].mean()
            i = np.argmin((Y[m] - cy) ** 2 + (Z[m] - cz) ** 2)
            parts.append((float(Y[m][i]), float(Z[m][i]), float(sizes[k])))
        if not parts:
            continue
        if t == Tissue.MUSCLE:
            # One band often holds the SCM and the strap muscles: name the SCM where the band
            # is thickest toward the side (largest y), the straps at its medial end.
            m = labels == t
            ym, zm = Y[m], Z[m]
            lateral = ym > np.percentile(ym, 55)
            i = np.argmin((ym - np.median(ym[lateral])) ** 2 + (zm - np.median(zm[lateral])) ** 2 + 1e9 * ~lateral)
            out.append(("SCM", float(ym[i]), float(zm[i])))
            j = np.argmin(np.abs(ym))
            if ym[j] < 0.6 * ym[i]:
                out.append(("strap m.", float(ym[j]), float(zm[j])))
        elif t == Tissue.BONE:
            parts.sort(key=lambda p: abs(p[0]))
            out.append(("vertebral body" if abs(parts[0][0]) < 0.01 else "transverse proc.", parts[0][0], parts[0][1]))
            out += [("transverse proc.", y, z) for y, z, _ in parts[1:2]]
        elif t == Tissue.FAT:
            y, z, _ = parts[0]
            out.append((_SECTION_NAMES[t.name], y, z))
        else:
            out += [(_SECTION_NAMES[t.name], y, z) for y, z, _ in parts[:1]]
    return out


def draw_section_sketch(ax: Any, anat: Any, T: np.ndarray, probe: ProbeSpec, tissue_props: Any,
                        ijv_compression: float = 0.0, spacing: float = 0.4e-3) -> None:
    """Labelled sketch of the textbook axial section through the probe's image plane.

    The patient's right half-neck at the height of the probe, seen from the feet
    (radiological convention: the patient's right on the left, anterior up), coloured by
    tissue and annotated with the named structures; the probe footprint and the imaged
    rectangle are drawn on it, so the B-mode image beside it can be read against anatomy.
    """
    x = float(T[0, 3] + 0.5 * probe.depth_mm * 1e-3 * T[0, 2])  # height of the image centre
    R = anat.neck.radius
    zc = float(anat.neck.axis_z(np.array(x)))
    ys = np.arange(-0.022, R + 0.006, spacing)
    zs = np.arange(zc - 0.030, zc + R + 0.006, spacing)
    Y, Z = np.meshgrid(ys, zs, indexing="ij")
    pts = np.stack([np.full(Y.size, x), Y.ravel(), Z.ravel()], axis=1)
    lab = anat.labels_at(pts, ijv_compression).reshape(Y.shape)
    palette = np.zeros((256, 3))
    for tissue, props in tissue_props.items():
        palette[int(tissue)] = props.color
    # Muted textbook colours: the label colours blended toward white; outside stays white.
    rgb = 0.55 * palette[lab] / 255.0 + 0.45
    rgb[lab == 0] = 1.0
    ax.imshow(np.transpose(rgb, (1, 0, 2)), origin="lower",
              extent=(ys[0] * 1e3, ys[-1] * 1e3, zs[0] * 1e3, zs[-1] * 1e3), aspect="equal")
    for name, y, z in section_structures(lab, ys, zs):
        ax.annotate(name, (y * 1e3, z * 1e3), fontsize=6.5, ha="center", va="center", color="black",
                    bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.7))
    half = probe.footprint_mm * 1e-3 / 2.0
    depth = probe.depth_mm * 1e-3
    o, ey, ez = T[:3, 3], T[:3, 1], T[:3, 2]
    rect = np.array([o - half * ey, o + half * ey, o + half * ey + depth * ez, o - half * ey + depth * ez])
    ax.add_patch(Polygon(rect[:, 1:] * 1e3, closed=True, fill=False, edgecolor="tab:blue", linewidth=1.0,
                         linestyle="--"))
    ax.plot(rect[:2, 1] * 1e3, rect[:2, 2] * 1e3, color="tab:blue", linewidth=3.5, solid_capstyle="butt")
    ax.annotate("probe", tuple(o[1:] * 1e3), xytext=(0, 8), textcoords="offset points", fontsize=7,
                color="tab:blue", ha="center")
    # Image column 0 (probe -y) marked, so the sketch and the image can be matched side by side.
    ax.plot(*(rect[0, 1:] * 1e3), "o", color="tab:blue", markersize=3)
    ax.invert_xaxis()  # patient's right on the viewer's left, as in the B-mode image
    ax.set_xlabel("patient y, right lateral (mm)  [viewed from the feet]", fontsize=8)
    ax.set_ylabel("patient z, anterior (mm)", fontsize=8)
    ax.set_title(f"Axial section at x = {x * 1e3:.0f} mm (dot: image left edge)", fontsize=9)
    ax.tick_params(labelsize=7)


def _vessel_outline(centerline: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """Polygon (mm) of a vessel projected on the patient x-y plane: centreline +- radius."""
    xy = centerline[:, :2] * 1e3
    t = np.gradient(xy, axis=0)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    n = np.stack([-t[:, 1], t[:, 0]], axis=1)
    r = radius[:, None] * 1e3
    return np.concatenate([xy + r * n, (xy - r * n)[::-1]])


def _draw_top_view(ax: Any, anat: Any, poses: dict[str, np.ndarray], probe: ProbeSpec) -> None:
    for name, vessel in anat.vessels.items():
        colour = _VESSEL_COLOURS.get(name, "grey")
        ax.add_patch(Polygon(_vessel_outline(vessel.centerline, vessel.radius), closed=True,
                             facecolor=colour, alpha=0.35, edgecolor=colour, linewidth=0.5))
        c = vessel.centerline * 1e3
        ax.plot(c[:, 0], c[:, 1], color=colour, linewidth=1.0, label=name)
    b = anat.bifurcation * 1e3
    ax.plot(b[0], b[1], "k+", markersize=10, label="bifurcation")
    half = probe.footprint_m / 2.0
    thick = probe.slice_thickness_mm * 1e-3 / 2.0
    for i, (title, T) in enumerate(poses.items()):
        # Face rectangle: footprint along probe y, slice thickness along probe x.
        corners = [(-thick, -half), (thick, -half), (thick, half), (-thick, half)]
        pts = np.array([T[:3, 3] + ex * T[:3, 0] + ey * T[:3, 1] for ex, ey in corners]) * 1e3
        ax.add_patch(Polygon(pts[:, :2], closed=True, fill=False, edgecolor=f"C{i}", linewidth=1.5))
        end = (T[:3, 3] + half * T[:3, 1]) * 1e3  # the +y end of the array
        ax.plot(end[0], end[1], "o", color=f"C{i}", markersize=3)
        ax.annotate(title, pts[:, :2].mean(axis=0), fontsize=6, color=f"C{i}", ha="center", va="bottom",
                    xytext=(0, 4 + 7 * (i % 3)), textcoords="offset points")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("patient x, cranial (mm)", fontsize=8)
    ax.set_ylabel("patient y, right lateral (mm)", fontsize=8)
    ax.set_title("Vessel tree (top view) and probe footprints (dot: array +y end)", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    ax.tick_params(labelsize=7)
    ax.autoscale_view()


def _is_transverse(v: GalleryView) -> bool:
    return "transverse" in v.view or v.view == "bifurcation_two_lumens"


def render_gallery(
    subject: Any,
    out_dir: str | Path,
    probe: ProbeSpec = ProbeSpec(),
    seed: int = 0,
    views: tuple[GalleryView, ...] = GALLERY_VIEWS,
) -> list[Path]:
    """Render the gallery of ``subject`` (an ``ultrahit.anatomy.Subject``) into ``out_dir``.

    Returns the written PNG paths: one per view (B-mode + label overlay, and for transverse
    views the labelled textbook section beside them), ``top_view.png`` and ``gallery.png``
    (all B-mode panels on one sheet).
    """
    from ultrahit.anatomy import TISSUE_PROPS, standard_views

    if not views:
        raise ValueError("views must name at least one gallery view")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    anat = subject.anatomy()
    named = dict(standard_views(anat))
    named["bifurcation_two_lumens"] = bifurcation_two_lumens_pose(anat)
    unknown = sorted({v.view for v in views} - set(named))
    if unknown:
        raise ValueError(f"unknown standard view(s) {unknown}; available: {sorted(named)}")
    renderer = UltrasoundRenderer(anat, probe, seed=seed)
    frames = [(v, renderer.render(named[v.view], force_n=v.force_n)) for v in views]
    paths: list[Path] = []
    for v, frame in frames:
        transverse = _is_transverse(v)
        fig, axes = plt.subplots(1, 3 if transverse else 2, figsize=(12.5 if transverse else 8.0, 4.2),
                                 constrained_layout=True)
        _draw_view(axes[0], axes[1], frame, v.title, probe, TISSUE_PROPS)
        if transverse:
            draw_section_sketch(axes[2], anat, named[v.view], probe, TISSUE_PROPS, frame.ijv_compression)
        path = out / f"{v.key}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)

    footprints = {v.title: named[v.view] for v in views if v.view != "ijv_transverse" or v.force_n >= 8.0}
    pts = np.concatenate([v.centerline for v in anat.vessels.values()] + [T[:3, 3][None] for T in footprints.values()])
    span = np.ptp(pts[:, :2], axis=0) + 0.012
    fig, ax = plt.subplots(figsize=(11.0, float(np.clip(11.0 * span[1] / span[0] + 1.2, 3.0, 8.0))),
                           constrained_layout=True)
    _draw_top_view(ax, anat, footprints, probe)
    path = out / "top_view.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    paths.append(path)

    rows = (len(frames) + 1) // 2 + 1
    fig = plt.figure(figsize=(15.0, 3.9 * rows), constrained_layout=True)
    grid = fig.add_gridspec(rows, 4)
    for i, (v, frame) in enumerate(frames):
        r, c = divmod(i, 2)
        _draw_view(fig.add_subplot(grid[r, 2 * c]), fig.add_subplot(grid[r, 2 * c + 1]), frame, v.title, probe,
                   TISSUE_PROPS)
    _draw_top_view(fig.add_subplot(grid[rows - 1, :]), anat, footprints, probe)
    fig.suptitle(f"UltraHiT B-mode renderer, subject {subject.subject_id}, probe {probe.name}", fontsize=11)
    path = out / "gallery.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    paths.append(path)
    return paths
