"""Outputs of ``egotrack track``: results.json, the tracks table, report.md and figures, published as a set.

* ``tracks.parquet`` (pyarrow) or ``tracks.csv``: one row per (tracker, scene, scan, confirmed
  track) of egotrack's trackers — :func:`egotrack.tracking.tracks_table`'s columns (state and
  covariance in the ego frame) plus ``tracker`` and ``scene``, and where the scene has a global
  ego pose ``x_global``, ``y_global``, ``cov_global_*`` with the ego pose's uncertainty
  (``ego_pose_std_m``, ``ego_heading_std_rad``) added (:func:`egotrack.tracking.global_positions`);
* ``tracks_ego_frame.png``: the truth and the confirmed tracks in the ego frame over the whole
  scene; ``gospa_over_time.png``: GOSPA per scan of every tracker and the parts of the first one;
* ``report.md`` and ``results.json`` (:meth:`~egotrack.experiments.tracking.TrackingResult.summary`).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from ..tracking import global_positions, tracks_table
from .outputs import json_text, write_atomically
from .tracking import TrackingResult

#: The files ``egotrack track`` may write (its output family ``track``).
FILES = ("tracks_ego_frame.png", "gospa_over_time.png", "tracks.parquet", "tracks.csv", "report.md", "results.json")


def table(res: TrackingResult) -> dict[str, np.ndarray]:
    """The tracks table of egotrack's trackers (module docstring), as columns."""
    cfg = res.config
    parts = []
    pose_cov = np.diag([cfg.ego_pose_std_m**2, cfg.ego_pose_std_m**2, cfg.ego_heading_std_rad**2])
    for name, runs in res.runs.items():
        if not name.startswith("egotrack-"):
            continue
        for prep, run in zip(res.prepared, runs, strict=True):
            cols = tracks_table(run.results, run.state_names)
            rows = cols["scan"].size
            ego = prep.scene.ego.at(prep.scene.t[cols["scan"]]) if rows else None
            if rows and np.all(np.isfinite(ego["x"])):
                i, j = run.position_indices
                p = np.column_stack([cols[run.state_names[i]], cols[run.state_names[j]]])
                a, b = run.state_names[i], run.state_names[j]
                P = np.stack([np.stack([cols[f"cov_{a}_{a}"], cols[f"cov_{a}_{b}"]], -1),
                              np.stack([cols[f"cov_{a}_{b}"], cols[f"cov_{b}_{b}"]], -1)], -2)
                pg, Pg = global_positions(p, P, np.column_stack([ego["x"], ego["y"], ego["yaw"]]), pose_cov)
                cols.update({"x_global": pg[:, 0], "y_global": pg[:, 1], "cov_global_x_x": Pg[:, 0, 0],
                             "cov_global_x_y": Pg[:, 0, 1], "cov_global_y_y": Pg[:, 1, 1]})
            parts.append({"tracker": np.full(rows, name), "scene": np.full(rows, prep.scene.name), **cols})
    if not parts:
        return {}
    keys = [k for k in parts[0] if all(k in p for p in parts)]
    return {k: np.concatenate([p[k] for p in parts]) for k in keys}


def _write_table(cols: dict[str, np.ndarray], folder: Path) -> str:
    if importlib.util.find_spec("pyarrow") is not None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        pq.write_table(pa.table({k: pa.array(v.tolist() if v.dtype.kind in "OU" else v) for k, v in cols.items()}),
                       folder / "tracks.parquet")
        return "tracks.parquet"
    names = list(cols)
    rows = zip(*(cols[k] for k in names), strict=True)
    lines = [",".join(names)] + [",".join(str(v) for v in row) for row in rows]
    (folder / "tracks.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")
    return "tracks.csv"


def _figures(res: TrackingResult, folder: Path) -> list[str]:
    prep = res.prepared[0]
    names = list(res.runs)
    fig = Figure(figsize=(7, 6))
    ax = fig.subplots()
    sc = prep.scene
    for m in range(len(sc.target_ids)):
        ax.plot(sc.positions[:, m, 1], sc.positions[:, m, 0], "-", color="0.6", lw=2.5, alpha=0.6,
                label="truth" if m == 0 else None)
    if not sc.ground_truth:
        allz = np.concatenate([z for z in prep.z if z.size]) if any(z.size for z in prep.z) else np.zeros((0, 2))
        ax.plot(allz[:, 1], allz[:, 0], ".", color="0.6", ms=1.5, label="radar objects")
    shown = names[:1] + [n for n in names[1:] if n == "stonesoup-naive-cv"]
    for name, style in zip(shown, ("-", ":"), strict=False):
        run = res.runs[name][0]
        tracks: dict[int, list] = {}
        for k, r in enumerate(run.results):
            for i, p in zip(r.ids, run.positions(k), strict=True):
                tracks.setdefault(int(i), []).append(p)
        for n, pts in enumerate(tracks.values()):
            pts = np.array(pts)
            ax.plot(pts[:, 1], pts[:, 0], style, lw=1.0, label=f"{name} tracks" if n == 0 else None)
    fov = res.config.detections.field_of_view
    a = np.linspace(-fov.angle_rad / 2, fov.angle_rad / 2, 50)
    ax.plot(fov.range_m * np.sin(a), fov.range_m * np.cos(a), "k--", lw=0.6, label="field of view")
    ax.plot([0], [0], "k^", ms=8, label="ego")
    reach = 1.1 * fov.range_m
    ax.set(xlim=(-reach, reach), ylim=(-0.3 * reach, reach))
    ax.invert_xaxis()
    ax.set(title=f"{sc.name[:24]}: truth and confirmed tracks, ego frame", xlabel="y (left) [m]",
           ylabel="x (forward) [m]")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(folder / "tracks_ego_frame.png", dpi=80)
    out = ["tracks_ego_frame.png"]
    if not prep.scene.ground_truth:
        return out
    fig = Figure(figsize=(8, 6))
    top, bottom = fig.subplots(2, 1, sharex=True)
    t = sc.t - sc.t[0]
    for name in names:
        top.plot(t, res.scores[name][0].gospa, lw=1.0, label=name)
    s = res.scores[names[0]][0]
    bottom.stackplot(t, s.localisation, s.missed, s.false, labels=["localisation", "missed", "false"], alpha=0.8)
    for ax in (top, bottom):
        ax.fill_between(t, 0, 1, where=prep.turning, transform=ax.get_xaxis_transform(), color="0.9",
                        label="ego turning" if ax is top else None)
        ax.grid(alpha=0.3)
    top.set(title=f"{sc.name[:24]}: GOSPA (c = {res.config.gospa_cutoff_m:g} m, p = 2, α = 2)", ylabel="GOSPA [m]")
    bottom.set(title=f"{names[0]}: GOSPA² parts", xlabel="t [s]", ylabel="[m²]")
    top.legend(fontsize=7)
    bottom.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(folder / "gospa_over_time.png", dpi=80)
    return [*out, "gospa_over_time.png"]


def _detections(st: dict) -> str:
    """The detections' line of the report: the simulator's settings (simulated detections) and
    what the trackers assumed (``used_detection_settings``)."""
    assumed = (f"the trackers assume P_D {st['tracker_pd']:g}, clutter density {st['tracker_clutter_density']:.3g} "
               f"/m², σ {st['position_std_m']} m")
    if st["detections"] == "real":
        how = "estimated from the recording" if st["position_std_source"] == "estimated" else "configured"
        return f"real detections (the recording's); {assumed} ({how})"
    return f"sensor {st['sensor']}, P_D {st['pd']}, {st['clutter_per_scan']} clutter per scan; {assumed}"


def report_text(res: TrackingResult, figures: list[str], table_name: str | None) -> str:
    s = res.summary()
    st = s["settings"]
    lines = [f"# egotrack track: {s['scene']['source']}", "",
             f"Scenes: {', '.join(s['scene']['scenes'])} — {s['scene']['scans']} scans, "
             f"{s['scene']['turning_scans']} with the ego turning; {_detections(st)}, field of view "
             f"{st['fov_deg']}° / {st['range_m']} m; model {st['model']} ({st['variant']}); seed {st['seed']}.", "",
             "| tracker | GOSPA | turning | straight | loc. [m²] | missed [m²] | false [m²] | OSPA | ms/scan | "
             "confirmed | id switches |", "|---|---|---|---|---|---|---|---|---|---|---|"]

    def f(x, spec=".3f"):
        return "—" if x is None else format(x, spec)

    for name, r in s["trackers"].items():
        lines.append(f"| {name} | {f(r['gospa_mean'])} | {f(r['gospa_turning_mean'])} | "
                     f"{f(r['gospa_straight_mean'])} | {f(r['gospa_localisation'])} | {f(r['gospa_missed'])} | "
                     f"{f(r['gospa_false'])} | {f(r['ospa_mean'])} | {r['time_per_scan_ms']:.3f} | "
                     f"{r['confirmed_tracks_mean']:.2f} | {r['id_switches']} |")
    lines += ["", "GOSPA in m (mean over scans); its parts are the mean contributions to GOSPA² (Stone Soup's "
              "convention). See docs/tracking.md.", ""]
    if table_name:
        lines += [f"Tracks: `{table_name}` (egotrack's confirmed tracks per scan, ego frame"
                  + (", global frame" if "x_global" in table(res) else "") + ").", ""]
    lines += [f"![{n}]({n})\n" for n in figures]
    return "\n".join(lines)


def write_tracking(res: TrackingResult, out: str | Path, *, figures: bool = True) -> list[Path]:
    """Every output of a run into *out*, published as one set (family ``track``, results.json last)."""
    def write(tmp: Path) -> list[str]:
        names = _figures(res, tmp) if figures else []
        cols = table(res)
        tab = _write_table(cols, tmp) if cols else None
        (tmp / "report.md").write_text(report_text(res, names, tab), encoding="utf-8")
        (tmp / "results.json").write_text(json_text(res.summary()), encoding="utf-8")
        return [*names, *([tab] if tab else []), "report.md", "results.json"]

    return write_atomically(out, write, "track")


__all__ = ["FILES", "report_text", "table", "write_tracking"]
