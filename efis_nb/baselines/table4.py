"""The Table 4 protocol: an animated sequence supervised at keyframes, against end poses, ARAP and the field
methods; and :func:`insd_pair`, the INSD column of Table 3 (INSD needs the same vertex correspondences).

K tracked vertices every few frames (:func:`keyframe_split`, :func:`sequence_supervision`); Chamfer and
Hausdorff on the frames not supervised (:func:`sequence_experiment`) for EFIS with the keyframe loss,
EFIS on the two end poses only, and ARAP in-betweens (:mod:`efis_nb.edit.arap`). The paper's numbers
(:data:`PAPER_TABLE4`) are for the DeformingThings4D bear: only the ordering compares with ours.

Two sequences with exact per-vertex ground truth stand in for the bear: the articulated figure
(:func:`efis_nb.surfaces.figure.figure_path`, piecewise rigid: ARAP's best case) and
:func:`bend_bulge_sequence`, a smooth non-rigid deformation of a built-in shape (the bar bends and swells
in the middle: its edges stretch, which ARAP's rigidity prior resists).
"""
from __future__ import annotations

import time

import numpy as np
import torch
import trimesh

from efis_nb.morphing import metrics, task
from efis_nb.morphing.correspondence import _mesh_of, split_vertices
from efis_nb.surfaces import implicit as _imp
from efis_nb.surfaces import shapes as _shapes

__all__ = ['PAPER_TABLE4', 'PEER_NAMES', 'BendBulge', 'insd_pair', 'bend_bulge_sequence',
           'format_table4', 'keyframe_split', 'sequence_experiment', 'sequence_supervision']


#: Table 4 of the paper (running bear, 100 vertices every 5 frames): Chamfer x1e3, Hausdorff x1e2.
PAPER_TABLE4: dict[str, tuple[float, float]] = {
    "EFIS": (4.34, 6.03), "ARAP": (7.29, 13.72), "NISE": (37.0, 23.0), "ADADIV": (63.0, 33.0),
    "LipMLP": (73.0, 35.0), "INSD": (51.0, 32.0)}


# ----------------------------------------------------------------------------------------- Table 4
class BendBulge(_imp.Implicit):
    """A shape g deformed by the smooth map D_t (3D), as an implicit: g_t(y) = g(D_t^{-1}(y)).

    D_t(x) = (x1, s x2, s x3 + t a (x1^2 - m)), s = 1 + t b exp(-(x1 / w)^2): along x1 the shape bends
    (a parabola of depth ``t a``, ``m`` keeps its mean height) and swells in the middle (by ``1 + t b``
    across, over a width ``w``). D_t keeps x1, so its inverse is closed-form:
    x = (y1, y2 / s, (y3 - t a (y1^2 - m)) / s). D_0 is the identity; every D_t is a diffeomorphism (s > 0)
    and, for b != 0 or a != 0, not a rigid motion: lengths change (:func:`efis_nb.edit.arap.edge_strain`).
    """

    def __init__(self, g: _imp.Implicit, t: float, *, bend: float = 0.6, bulge: float = 0.8, width: float = 0.35,
                 mean: float = 0.64 / 3):
        super().__init__()
        if g.dim != 3:
            raise ValueError(f"BendBulge deforms 3D shapes, got dim {g.dim}")
        if not width > 0 or 1.0 + float(t) * min(float(bulge), 0.0) <= 0:
            raise ValueError(f"need width > 0 and a positive scale 1 + t bulge, got width {width}, t {t}, "
                             f"bulge {bulge}")
        self.g, self.dim = g, 3
        self.t, self.bend, self.bulge, self.width, self.mean = (float(v) for v in (t, bend, bulge, width, mean))

    def _scale(self, x1):
        return 1.0 + self.t * self.bulge * torch.exp(-(x1 / self.width) ** 2)

    def forward_map(self, x: torch.Tensor) -> torch.Tensor:
        """D_t(x) for (N, 3) points."""
        s = self._scale(x[:, 0])
        return torch.stack([x[:, 0], s * x[:, 1], s * x[:, 2] + self.t * self.bend * (x[:, 0] ** 2 - self.mean)], 1)

    def inverse_map(self, y: torch.Tensor) -> torch.Tensor:
        """D_t^{-1}(y) for (N, 3) points."""
        s = self._scale(y[:, 0])
        return torch.stack([y[:, 0], y[:, 1] / s, (y[:, 2] - self.t * self.bend * (y[:, 0] ** 2 - self.mean)) / s], 1)

    def _eval(self, y):
        return self.g(self.inverse_map(y))

    def extra_repr(self):
        return f"t={self.t:g}, bend={self.bend:g}, bulge={self.bulge:g}, width={self.width:g}"


def bend_bulge_sequence(times, base: str = "bar", *, res: int | None = None, **deformation) -> list:
    """A smooth, non-rigid animated sequence with exact per-vertex correspondences: the built-in shape
    ``base`` deformed by :class:`BendBulge` at each t in ``times`` (``deformation``: its ``bend``,
    ``bulge``, ``width``, ``mean``). Frame k is a :class:`~efis_nb.surfaces.shapes.Shape` whose implicit is
    g(D_t^{-1}(.)) and whose mesh is the base mesh with its vertices moved by D_t (the same faces: vertex i
    corresponds to vertex i in every frame), so the vertices lie on the zero set to the base mesh's accuracy.
    """
    shape = _shapes.get(base, res=res)
    if shape.dim != 3 or shape.mesh is None:
        raise ValueError(f"bend_bulge_sequence needs a 3D shape with a mesh, got {base!r}")
    V = torch.as_tensor(np.asarray(shape.mesh.vertices), dtype=torch.float64)
    frames = []
    for t in np.asarray(times, dtype=np.float64):
        g = BendBulge(shape.implicit, float(t), **deformation)
        with torch.no_grad():
            moved = g.forward_map(V).numpy()
        frames.append(_shapes.Shape(name=f"{base}_bend_bulge_t{t:.3f}", dim=3, implicit=g,
                                    mesh=trimesh.Trimesh(moved, np.asarray(shape.mesh.faces), process=False),
                                    genus=shape.genus, description=f"{base} bent and bulged ({g.extra_repr()})",
                                    resolution=shape.resolution))
    return frames


def keyframe_split(n_frames: int, every: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Frame indices supervised (0, every, 2 every, ..., and the last frame) and the others (Table 4)."""
    if isinstance(n_frames, bool) or int(n_frames) != n_frames or n_frames < 2:
        raise ValueError(f"n_frames must be an int >= 2, got {n_frames!r}")
    if isinstance(every, bool) or int(every) != every or every < 1:
        raise ValueError(f"every must be a positive int, got {every!r}")
    key = np.union1d(np.arange(0, int(n_frames), int(every)), [int(n_frames) - 1])
    return key, np.setdiff1d(np.arange(int(n_frames)), key)


def sequence_supervision(frames, times, tracked_idx, key_frames) -> tuple[np.ndarray, np.ndarray]:
    """Keyframe times (F,) and the tracked vertices' positions (F, K, 3) for the keyframe loss.

    ``frames``: meshes (or Shapes) of the sequence, vertex i corresponding across frames; ``times``: their
    times; ``tracked_idx``: the K supervised vertices; ``key_frames``: indices of the supervised frames.
    """
    meshes = [_mesh_of(f) for f in frames]
    if len(meshes) != len(times):
        raise ValueError(f"one time per frame: {len(meshes)} frames, {len(times)} times")
    nv = {len(m.vertices) for m in meshes}
    if len(nv) != 1:
        raise ValueError(f"the frames must correspond vertex by vertex, got vertex counts {sorted(nv)}")
    idx = np.asarray(tracked_idx, dtype=np.int64)
    kf = np.asarray(key_frames, dtype=np.int64)
    return (np.asarray(times, dtype=np.float64)[kf],
            np.stack([np.asarray(meshes[k].vertices)[idx] for k in kf]))


#: The field methods that :func:`sequence_experiment` can add, and their names in the table.
PEER_NAMES = {"nise": "NISE (keyframes)", "lipmlp": "LipMLP (keyframes)", "insd": "INSD (keyframes)",
              "adadiv": "ADADIV (keyframes)"}


def sequence_experiment(frames, times, *, every: int = 5, n_tracked: int = 100, method: str = "fps",
                        seed: int = 0, preset: str = "laptop", arap: bool = True, n_samples: int = 5000,
                        progress: bool = True, peers=(), peer_overrides: dict | None = None,
                        mesh_res: int = 64, **overrides) -> dict:
    """Table 4 analog on a sequence with per-vertex ground truth.

    ``n_tracked`` vertices (:func:`split_vertices`) are supervised at every ``every``-th frame
    (:func:`keyframe_split`); the methods are measured by Chamfer and Hausdorff distances
    (:func:`efis_nb.morphing.metrics.sequence_distances`) to the ground-truth meshes at the *other* frames:

    * ``"EFIS (keyframes)"``: a morph from the first to the last frame with the keyframe loss on the
      tracked vertices (:func:`efis_nb.losses.terms.keyframe_loss`); its frames are the first mesh advected,
      phi((x, 0), t) (an explicit flow moves the mesh, no marching cubes);
    * ``"EFIS (end poses)"``: the same flow trained on the two end frames only, the tracked vertices as
      landmarks there (Eq. 14);
    * ``"ARAP (keyframes)"``: :func:`efis_nb.edit.arap.arap_sequence` of the first mesh with the same
      constraints (tracked vertices at the keyframes, linearly interpolated in between);
    * each of ``peers`` (keys of :data:`PEER_NAMES`: ``"nise"``, ``"lipmlp"``, ``"insd"``, ``"adadiv"``),
      :func:`efis_nb.baselines.peers.fit_peer` on the first and last frames with the same keyframes, used as
      the paper says (Table 4): NISE, LipMLP and ADADIV "implicitly", the tracked points on the zero level
      set at their times; INSD also explicitly (its velocity carries them). Their frames are the zero sets of
      f(., t) (marching cubes at ``mesh_res`` over [-1.2, 1.2]^3), an empty one counted as infinitely far.
      ``peer_overrides``: {method: training settings} (a method not named there trains with ``overrides``,
      EFIS's; each method has its own cost per step, so a comparison at equal steps is not one at equal time).

    The frames are used as given: ``equalise_volumes`` is off (rescaling one end would contradict the
    keyframes in between), whatever the preset says.

    Returns
    -------
    dict with ``methods`` ({name: sequence_distances dict, plus ``seconds``}), ``key_frames``,
    ``other_frames``, ``tracked_idx``, ``runs`` ({name: MorphResult or PeerResult}), ``frames`` ({name: list
    of meshes at the other frames})
    """
    from efis_nb.edit import arap as _arap
    from efis_nb.morphing import fields
    from efis_nb.util.device import progress as bar
    meshes = [_mesh_of(f) for f in frames]
    times = np.asarray(times, dtype=np.float64)
    if times[0] != 0.0 or times[-1] != 1.0:
        raise ValueError(f"the sequence must run from t = 0 to t = 1, got times {times[0]} ... {times[-1]}")
    key, other = keyframe_split(len(meshes), every)
    n_v = len(meshes[0].vertices)
    tracked, _ = split_vertices(meshes[0], min(1.0, n_tracked / n_v), method=method, seed=seed)
    kt, kp = sequence_supervision(meshes, times, tracked, key)
    gt = [meshes[i] for i in other]
    out = {"methods": {}, "runs": {}, "frames": {}, "key_frames": key, "other_frames": other,
           "tracked_idx": tracked}
    s0, s1 = frames[0], frames[-1]
    unknown = sorted(set(peers) - set(PEER_NAMES))
    if unknown:
        raise ValueError(f"unknown peers {unknown}; expected some of {sorted(PEER_NAMES)}")
    jobs = (["EFIS (keyframes)", "EFIS (end poses)"] + (["ARAP (keyframes)"] if arap else [])
            + [PEER_NAMES[p] for p in peers])
    by_name = {v: k for k, v in PEER_NAMES.items()}
    peer_overrides = dict(peer_overrides or {})
    extra = sorted(set(peer_overrides) - set(peers))
    if extra:
        raise ValueError(f"peer_overrides names {extra}, which are not among the peers {list(peers)}")
    for name in bar(jobs, desc="Table 4 methods", disable=not progress):
        t = time.perf_counter()
        if name.startswith("EFIS"):
            kw = ({"keyframes": (kt, kp)} if name == "EFIS (keyframes)"
                  else {"landmarks": (kp[0], kp[-1])})
            res = task.morph(s0, s1, preset=preset, **kw, **{"equalise_volumes": False, **overrides})
            pred = [fields.advect(meshes[0], res.flow, float(times[i]), 0.0) for i in other]
            out["runs"][name] = res
        elif name in by_name:
            from efis_nb.baselines.peers import fit_peer
            kw = peer_overrides.get(by_name[name], overrides)
            res = fit_peer(by_name[name], s0, s1, preset=preset, keyframes=(kt, kp),
                           **{"equalise_volumes": False, **kw})
            pred = fields.mesh_sequence(res.field(), [float(times[i]) for i in other], res=mesh_res, bound=1.2,
                                        progress=False, allow_empty=True)
            out["runs"][name] = res
        else:
            pred = _arap.arap_sequence(meshes[0], tracked, kt, kp, times[other])
        seconds = time.perf_counter() - t
        out["frames"][name] = pred
        empty = [len(p.vertices) == 0 for p in pred]
        if any(empty):          # a field without a zero set at some frame: infinitely far there
            full = [i for i, e in enumerate(empty) if not e]
            part = (metrics.sequence_distances([pred[i] for i in full], [gt[i] for i in full], n_samples=n_samples,
                                               seed=seed) if full else {"chamfer": [], "hausdorff": []})
            ch, hd = np.full(len(pred), np.inf), np.full(len(pred), np.inf)
            ch[full], hd[full] = part["chamfer"], part["hausdorff"]
            dist = {"chamfer": ch, "hausdorff": hd, "chamfer_mean": np.inf, "hausdorff_mean": np.inf,
                    "chamfer_x1e3": np.inf, "hausdorff_x1e2": np.inf}
        else:
            dist = metrics.sequence_distances(pred, gt, n_samples=n_samples, seed=seed)
        out["methods"][name] = {**dist, "seconds": seconds, "empty_frames": int(sum(empty))}
    return out


def format_table4(result: dict, *, paper: bool = True) -> str:
    """Text table of :func:`sequence_experiment`'s Chamfer x1e3 and Hausdorff x1e2 and each method's seconds
    (training and its frames), the paper's values beside; a method with empty frames says how many."""
    lines = [f"{'method':<20}{'Chamfer x1e3':>14}{'Hausdorff x1e2':>16}{'training':>10}"]
    for name, m in result["methods"].items():
        if m.get("empty_frames"):
            n = len(m["chamfer"])
            cells = f"{'no zero set at ' + str(m['empty_frames']) + ' of ' + str(n) + ' frames':>30}"
        else:
            cells = f"{m['chamfer_x1e3']:>14.3g}{m['hausdorff_x1e2']:>16.3g}"
        lines.append(f"{name:<20}{cells}{m['seconds']:>9.0f}s")
    if paper:
        lines.append("")
        lines.append("paper, Table 4 (DeformingThings4D bear; its own normalisation):")
        for name, (c, h) in PAPER_TABLE4.items():
            lines.append(f"{name:<20}{c:>14.3g}{h:>16.3g}")
    return "\n".join(lines)


def insd_pair(source, target, *, fraction: float = 0.01, method: str = "fps", seed: int = 0,
              preset: str = "laptop", held_idx=None, options: dict | None = None, **overrides):
    """The INSD column of Table 3: INSD trained with ``fraction`` of the vertices as landmarks (its match
    term), the held-out vertices carried by its Euler path (:meth:`efis_nb.baselines.insd.INSDField.carry`)
    to t = 1 and compared with their counterparts, as :func:`efis_nb.morphing.correspondence.morph_pair` does for EFIS.

    Returns a :class:`~efis_nb.morphing.correspondence.PairRun` (``result`` a PeerResult, ``error`` on the
    held-out vertices, ``extra["landmark_error"]`` the same error on the trained landmarks: the gap between
    the two is what the paper calls overfitting "on the integration scheme", Sec. 6.2). The shapes are used as
    given (``equalise_volumes`` off).
    """
    from efis_nb.baselines.peers import fit_peer
    from efis_nb.morphing import correspondence as corr

    s0 = _shapes.get(source) if isinstance(source, str) else source
    s1 = _shapes.get(target) if isinstance(target, str) else target
    if not fraction > 0:
        raise ValueError(f"INSD needs landmarks: fraction must be > 0, got {fraction!r}")
    tr, held = corr.split_vertices(s0, fraction, method=method, seed=seed)
    held = held if held_idx is None else np.asarray(held_idx, dtype=np.int64)
    if np.intersect1d(held, tr).size:
        raise ValueError("held_idx overlaps the trained landmarks")
    a, b = corr.vertex_pairs(s0, s1, tr)
    t = time.perf_counter()
    res = fit_peer("insd", s0, s1, preset=preset, landmarks=(a, b), options=options,
                   **{"equalise_volumes": False, **overrides})
    seconds = time.perf_counter() - t
    ha, hb = corr.vertex_pairs(s0, s1, held)
    err = metrics.correspondence_error(res.model.carry(ha, [1.0])[0], hb)
    own = metrics.correspondence_error(res.model.carry(a, [1.0])[0], b)
    return corr.PairRun(res, tr, held, err, column="INSD", seconds=seconds, extra={"landmark_error": own})
