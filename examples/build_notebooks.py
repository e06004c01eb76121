"""Write the example notebooks of ``examples/`` (without outputs) from the cell sources below.

    python examples/build_notebooks.py        # rewrites examples/*.ipynb

The notebooks are executed top to bottom by tests/test_notebooks.py; edit the cells here, not in
the .ipynb files, and re-run this script.
"""

from __future__ import annotations

from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = Path(__file__).resolve().parent

QUICKSTART = [
    ("md", """# simfuse quickstart: repair pseudo labels on the synthetic world

SimFuse3D repairs a target-domain teacher's pseudo labels with labelled source objects:

1. **Object Memory** — source ground-truth objects, encoded by a non-parametric Point-NN descriptor
   (method.md §2); a pseudo box whose points look like a memory entry (gated retrieval) is *matched*.
2. **Target Simulation** — the matched source object's points are rotated to the target's view and
   replace the pseudo box's points; the box becomes the source box, aligned (method.md §3).
3. **CMLR** — box-regression weights from the pseudo-label scores (method.md §4).

Here a *vehicle* LiDAR provides the source objects and a *drone* LiDAR is the target platform.
Everything runs on the bundled ray-casting world in well under a minute."""),
    ("code", """import numpy as np
import matplotlib.pyplot as plt

import simfuse
from simfuse.synthetic import generate_scenes, emulate_teacher
from simfuse.io import instances_from_scenes
from simfuse.simulation import simulation_preset

print("simfuse", simfuse.__version__)"""),
    ("md", """## 1. Source scenes -> Object Memory
Every platform sees the same world for the same scene seed, so the source scenes use other seeds
than the target scenes (the memory must not contain the target's own cars). The default repair's
verified gate takes its thresholds from the memory's calibration, fitted on labelled *source*
scenes only (`simfuse.gate.calibrate`; without it the gate warns and uses built-in thresholds)."""),
    ("code", """source_scenes = generate_scenes("vehicle", range(50_000, 50_008), progress=False)
memory = simfuse.ObjectMemory.build(instances_from_scenes(source_scenes), progress=False)
memory = simfuse.gate.calibrate(memory, source_scenes, seed=0, progress=False)
memory"""),
    ("md", "## 2. Target scenes and a teacher's pseudo labels"),
    ("code", """target_scenes = generate_scenes("drone", range(3), progress=False)
scene = target_scenes[0]
pseudo = emulate_teacher(scene, seed=0)
print(scene)
print(f"{len(scene.boxes)} GT cars, {len(pseudo.boxes)} pseudo boxes "
      f"({int((pseudo.gt_index < 0).sum())} false positives), scores {pseudo.scores.min():.2f}..{pseudo.scores.max():.2f}")"""),
    ("md", "## 3. Repair one scan (gated retrieval + Target Simulation)"),
    ("code", """config = simfuse.RepairConfig()  # the verified gate; the paper's repair:
# config = simfuse.RepairConfig.paper(simulation=simulation_preset("vehicle", "drone"))
out = simfuse.repair_scan(scene.points, pseudo.boxes, pseudo.labels, pseudo.scores, memory,
                          origin=scene.origin, config=config)
print(f"simulated {out.simulated.sum()} of {len(out.simulated)} pseudo boxes; "
      f"scan {len(scene.points)} -> {len(out.points)} points")"""),
    ("md", "Bird's-eye view of the repaired scan: red = pseudo boxes, blue = replacement boxes, dashed green = GT."),
    ("code", """def outline(b):
    c, s = np.cos(b[6]), np.sin(b[6])
    x = np.array([1, 1, -1, -1, 1]) * b[3] / 2
    y = np.array([1, -1, -1, 1, 1]) * b[4] / 2
    return b[0] + c * x - s * y, b[1] + s * x + c * y

fig, ax = plt.subplots(figsize=(7, 7))
p = out.points
keep = (np.abs(p[:, 0]) < 35) & (np.abs(p[:, 1]) < 35)
ax.scatter(p[keep, 0], p[keep, 1], s=0.2, c=p[keep, 2], cmap="viridis")
for b in scene.boxes:
    ax.plot(*outline(b), "g--", lw=0.8)
for b, sim, r in zip(pseudo.boxes, out.simulated, out.boxes):
    ax.plot(*outline(b), color="tab:red", lw=0.8)
    if sim:
        ax.plot(*outline(r), color="tab:blue", lw=0.8)
ax.set_xlim(-35, 35); ax.set_ylim(-35, 35); ax.set_aspect("equal")
ax.set_title("drone scan after repair")
plt.show()"""),
    ("md", """## 4. Measure the repair against GT
`repair_report` pairs every pseudo object with its GT before and after; `reliability_table` is the
paper's Fig. 5 (fraction with IoU >= 0.5 by teacher confidence x points in the box)."""),
    ("code", """from simfuse.metrics import repair_report, reliability_table, match_to_gt, plot_reliability
from simfuse.boxes import points_in_boxes_mask

rep = repair_report(scene.boxes, pseudo.boxes, out.boxes, out.simulated, scene.points, out.points)
for k in ("iou_3d", "yaw_axis_error", "points", "consistency"):
    print(f"{k:16s} before {getattr(rep.all, k + '_before').mean:8.3f}   after {getattr(rep.all, k + '_after').mean:8.3f}")

iou = match_to_gt(pseudo.boxes, scene.boxes).iou
n_pts = points_in_boxes_mask(scene.points, pseudo.boxes).sum(axis=1)
table = reliability_table(iou, pseudo.scores, n_pts)
print("Q (all pseudo boxes) =", round(table.q_all, 3))"""),
    ("code", """import tempfile, pathlib
from IPython.display import Image, display

tmp = pathlib.Path(tempfile.mkdtemp())
display(Image(filename=str(plot_reliability(table, tmp / "reliability.png", title="drone teacher"))))"""),
    ("md", """## 5. The same, end to end: `simfuse demo`
`run_demo` (the `simfuse demo` command, what `make demo` runs) does all of the above over many
frames and writes `report.json` and pictures. Here at a tiny size."""),
    ("code", """from simfuse.cli.demo import run_demo, format_summary

report = run_demo("vehicle", "drone", frames=1, source_frames=3, out=tmp / "demo", progress=False)
print(format_summary(report))"""),
    ("code", """display(Image(filename=report["files"]["objects"], width=900))"""),
]

GT_DATABASE = [
    ("md", """# Building an Object Memory from an OpenPCDet gt database

Detection codebases already cut every labelled object out of their training scans into a *gt
database* (`create_groundtruth_database` in OpenPCDet: `kitti_dbinfos_train.pkl` +
`gt_database/*.bin`). simfuse builds its Object Memory (method.md §2.3) straight from it.

This notebook writes a real-format OpenPCDet gt database from synthetic *vehicle* scenes into a
temporary directory, then builds, saves, loads and inspects the memory — with the Python API and
with the `simfuse memory` command."""),
    ("code", """import pathlib, pickle, tempfile
import numpy as np

import simfuse
from simfuse.synthetic import generate_scenes
from simfuse.io import write_openpcdet_gt_database, read_dbinfos, iter_openpcdet_gt_database

root = pathlib.Path(tempfile.mkdtemp()) / "kitti_like"
scenes = generate_scenes("vehicle", range(50_000, 50_006), progress=False)
dbinfos = write_openpcdet_gt_database(scenes, root, dataset="kitti")
print(dbinfos)
print(sorted(p.name for p in (root / "gt_database").iterdir())[:5], "...")"""),
    ("md", "The pickle maps class name -> one record per GT box, exactly as OpenPCDet writes it:"),
    ("code", """infos = read_dbinfos(dbinfos)
rec = infos["Car"][0]
print({k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in rec.items()})
pts = np.fromfile(root / rec["path"], dtype=np.float32).reshape(-1, 4)
print("points relative to the box centre:", pts.shape, pts[:, :3].mean(axis=0).round(2))"""),
    ("md", """## Build the memory
`iter_openpcdet_gt_database` turns each record back into a `SourceInstance` (points in the source
sensor frame, box, label = position in `classes` + 1). Empty records are skipped."""),
    ("code", """instances = list(iter_openpcdet_gt_database(dbinfos, classes=["Car"], min_points=1))
memory = simfuse.ObjectMemory.build(instances, config=simfuse.MemoryConfig(), progress=False)
print(memory, "- skipped", memory.n_skipped)"""),
    ("code", """memory_dir = root.parent / "memory_car"
memory.save(memory_dir)
loaded = simfuse.ObjectMemory.load(memory_dir)
assert len(loaded) == len(memory)
print(sorted(p.name for p in memory_dir.iterdir()))"""),
    ("md", """## Inspect it
The leave-one-out similarity study shows how similar entries are to their nearest other-frame
neighbours — the scale against which the gate thresholds `delta_1`, `delta_n` are set."""),
    ("code", """import matplotlib.pyplot as plt

study = simfuse.memory.similarity_study(loaded, n_queries=min(100, len(loaded)), seed=0)
print("gate: delta_1 =", loaded.config.delta_1, " delta_n =", loaded.config.delta_n)

fig, (a0, a1) = plt.subplots(1, 2, figsize=(10, 3.5))
a0.hist(np.asarray(loaded.points_per_entry), bins=np.geomspace(1, 4096, 25))
a0.set_xscale("log"); a0.set_xlabel("points per entry"); a0.set_ylabel("entries")
top1 = study.similarity[:, 0]
a1.hist(top1[np.isfinite(top1)], bins=30, color="tab:green")
a1.axvline(loaded.config.delta_1, color="k", ls="--", label="delta_1")
a1.set_xlabel("leave-one-out top-1 cosine"); a1.legend()
plt.show()
study.as_dict()"""),
    ("md", "## The same with the command-line tool"),
    ("code", """from simfuse.cli import main

cli_dir = root.parent / "memory_cli"
rc = main(["--quiet", "memory", "build", "--dbinfos", str(dbinfos), "--classes", "Car", "--out", str(cli_dir)])
rc = rc or main(["memory", "inspect", str(cli_dir), "--study-queries", "50"])
print("exit code", rc)"""),
    ("md", """## Query it with a target pseudo box
A drone scan's pseudo boxes are cropped, encoded and passed through the gate (method.md §2.4)."""),
    ("code", """from simfuse.synthetic import generate_scene, emulate_teacher

scene = generate_scene("drone", 3)
pseudo = emulate_teacher(scene, seed=3)
res = loaded.query(scene.points, pseudo.boxes, origin=scene.origin)
print(f"accepted {res.accepted.sum()} of {len(res.accepted)}; top-1 similarity of the first five:",
      np.round(res.similarity[:5], 4))"""),
]

CMLR = [
    ("md", """# CMLR: confidence-guided localisation weights in a loss

CMLR (paper §III-D, method.md §4) down-weights the *box-regression* loss of unreliable pseudo
objects: `w~ = max(s**gamma, omega_min)`, `w = beta * w~ + (1 - beta)`; simulated replacements and
source objects weigh 1. The branch loss is `sum_i w_i L_i / max(1, sum_i w_i)` over the units the
detector already averages over (positive anchors, foreground RoIs). Classification losses are
untouched."""),
    ("code", """import numpy as np
import matplotlib.pyplot as plt
import torch

import simfuse
from simfuse.cmlr import CMLRConfig, cmlr_weights, weighted_loss, unit_weights

s = np.linspace(0, 1, 201)
fig, ax = plt.subplots(figsize=(6, 4))
for gamma, omega_min, beta in [(1.0, 0.1, 0.5), (1.0, 0.1, 1.0), (2.0, 0.1, 1.0), (0.5, 0.3, 1.0), (1.0, 0.1, 0.0)]:
    ax.plot(s, cmlr_weights(s, gamma=gamma, omega_min=omega_min, beta=beta),
            label=f"gamma={gamma:g}, omega_min={omega_min:g}, beta={beta:g}")
d = CMLRConfig()
ax.set_xlabel("pseudo-label score s"); ax.set_ylabel("weight w")
ax.set_title(f"CMLR weight curves (default: gamma={d.gamma:g}, omega_min={d.omega_min:g}, beta={d.beta:g})")
ax.legend(fontsize=8)
plt.show()"""),
    ("md", """## Weights of a frame's pseudo objects
Teacher scores of a drone scan; the rows Target Simulation replaced get weight 1."""),
    ("code", """from simfuse.synthetic import generate_scene, emulate_teacher

scene = generate_scene("drone", 0)
pseudo = emulate_teacher(scene, seed=0)
simulated = pseudo.scores > 0.8          # stand-in for RepairedScan.simulated
w = CMLRConfig().weights(pseudo.scores, simulated=simulated)
rows = np.linspace(0, len(w) - 1, 8).astype(int)    # a spread of scores (pseudo labels are sorted by score)
print("score  simulated  weight")
for r in rows:
    print(f"{pseudo.scores[r]:5.2f}  {bool(simulated[r])!s:9}  {w[r]:.3f}")"""),
    ("md", """## In a regression loss (torch)
Per-object weights are mapped onto anchors through the detector's anchor -> GT assignment
(`unit_weights`), then `weighted_loss` normalises by the summed weight. With all weights 1 this
is exactly the usual mean over positive anchors."""),
    ("code", """torch.manual_seed(0)
n_obj, n_anchor = len(pseudo.scores), 400
assigned = torch.randint(0, n_obj, (n_anchor,))       # anchor -> object index (detector's assigner)
positive = torch.rand(n_anchor) < 0.1                   # foreground anchors
pred = torch.randn(n_anchor, 7, requires_grad=True)
target = torch.randn(n_anchor, 7)
per_unit = torch.nn.functional.smooth_l1_loss(pred, target, reduction="none")   # (U, 7)

ones = unit_weights(torch.ones(n_obj), assigned, positive)
usual = (per_unit.sum(dim=1) * positive).sum() / positive.sum().clamp(min=1)
print("all weights 1:", weighted_loss(per_unit.sum(dim=1), ones).item(), "== usual mean", usual.item())

wu = unit_weights(torch.as_tensor(w, dtype=torch.float32), assigned, positive)
loss = weighted_loss(per_unit, wu)
loss.backward()
print("CMLR loss", loss.item(), "| gradient rows of negative anchors are zero:",
      bool((pred.grad[~positive] == 0).all()))"""),
    ("md", """## Where it goes in OpenPCDet
`simfuse.integrations.openpcdet` carries the weights as a side key `gt_weights` through the data
pipeline and provides the loss hooks (`anchor_reg_weights`, `roi_reg_weights`, ...);
examples/openpcdet/README.md has the patch."""),
    ("code", """import simfuse.integrations.openpcdet as sp
print([n for n in sp.__all__ if "weights" in n])"""),
]

NOTEBOOKS = {
    "quickstart.ipynb": QUICKSTART,
    "gt_database_memory.ipynb": GT_DATABASE,
    "cmlr_loss.ipynb": CMLR,
}


def build(cells) -> nbformat.NotebookNode:
    nb = new_notebook(cells=[new_markdown_cell(src) if kind == "md" else new_code_cell(src) for kind, src in cells])
    for i, cell in enumerate(nb.cells):
        cell["id"] = f"cell-{i:02d}"  # stable ids: rebuilding gives the same file
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nb.metadata["language_info"] = {"name": "python"}
    return nb


def main() -> None:
    for name, cells in NOTEBOOKS.items():
        nb = build(cells)
        nbformat.validate(nb)
        path = HERE / name
        tmp = path.with_suffix(".ipynb.tmp")
        nbformat.write(nb, str(tmp))
        tmp.replace(path)
        print("wrote", path)


if __name__ == "__main__":
    main()
