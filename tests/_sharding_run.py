"""Subprocess side of tests/test_sharding.py (private): run with
``XLA_FLAGS=--xla_force_host_platform_device_count=2`` set before jax is imported.

``python tests/_sharding_run.py eval OUT [refine]``: the tiny scene localised without a mesh, on a
1-device mesh and on a 2-device mesh (batch 4: the 5 queries + a padded batch), into
OUT/{single,d1,d2}. ``... train OUT``: 3 steps on 1 and on 2 devices, their losses and
parameters to OUT/train.npz. ``... process OUT PID``: process PID of a 2-process eval on
localhost (coordinator port in $JAXLOC_TEST_PORT) into OUT/mp.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path[:0] = [str(Path(__file__).resolve().parents[1]), str(Path(__file__).parent)]

import numpy as np  # noqa: E402

from _map_fixtures import PatchExtractor, plane_frame, plane_map, plane_scene  # noqa: E402

BROKEN = 2  # the query whose image cannot be read


def tiny_scene():
    """A textured plane, an untrained field and keypoint points unprojected from one view;
    5 queries, the third unreadable (its status must not stop the others)."""
    import jax.numpy as jnp

    from jaxloc.data.types import Frame, Scene
    from jaxloc.errors import JaxlocError

    ex = PatchExtractor()
    nmap = plane_map(voxel=0.02, half=0.3).replace(extractor="patch")
    ref = plane_frame(0, 0.04, 0.03)
    kps = ex.detect(ref.rgb(), 300)
    cam, (u, v) = ref.camera, kps.uv.T
    z = ref.load_depth()[v.astype(int), u.astype(int)]
    xyz = np.stack([(u - float(cam.cx)) / float(cam.fx) * z,
                    (v - float(cam.cy)) / float(cam.fy) * z, z], -1) + ref.T_world_cam[:3, 3]
    n_f, n_k = nmap.num_field_points, len(xyz)
    nmap = nmap.replace(
        xyz_world=jnp.concatenate([nmap.xyz_world, jnp.asarray(xyz, jnp.float32)]),
        descriptors=jnp.asarray(kps.descriptors),
        scores=jnp.concatenate([nmap.scores, jnp.ones(n_k)]),
        is_keypoint=jnp.concatenate([nmap.is_keypoint, jnp.ones(n_k, bool)]))
    queries = [plane_frame(90 + i, 0.03 + 0.01 * i, 0.02 + 0.005 * i) for i in range(5)]

    def unreadable():
        raise JaxlocError("broken.png: cannot read the image")

    q = queries[BROKEN]
    queries[BROKEN] = Frame(q.name, q.camera, q.T_world_cam, unreadable)
    scene = Scene(name="plane", root=Path("/nonexistent/plane"),
                  references=plane_scene(6).references, queries=tuple(queries))
    return scene, nmap, ex


def configs(refine: bool):
    from jaxloc import eval as jeval
    from jaxloc.refine import RefineConfig

    return (jeval.EvalConfig(ransac_iterations=200, num_strips=0, refine=refine),
            RefineConfig(num_pixels=256, margin_px=4, min_valid_pixels=8, min_valid_fraction=0.0,
                         rerenders=1))


def run_eval(out: Path, refine: bool) -> None:
    from jaxloc import distributed
    from jaxloc import eval as jeval

    scene, nmap, ex = tiny_scene()
    cfg, rcfg = configs(refine)
    for name, mesh in (("single", None), ("d1", distributed.local_mesh(1)),
                       ("d2", distributed.local_mesh(2))):
        jeval.evaluate(scene, nmap, ex, out / name, cfg, rcfg, progress=False, mesh=mesh,
                       batch_size=1 if mesh is None else 4)


def run_train(out: Path) -> None:
    import dataclasses
    import tempfile

    import jax

    from jaxloc import distributed
    from jaxloc.train import build_cloud, load_references, sampling_for
    from jaxloc.train_state import init_state, make_train_step, ray_data
    from test_train import TINY

    cfg = dataclasses.replace(TINY, steps=3)
    refs = load_references(plane_scene(9), cfg)
    cloud, labels = build_cloud(refs, cfg, Path(tempfile.mkdtemp()), PatchExtractor())
    data = ray_data(cloud, refs.rgbs, refs.depths, refs.cameras, refs.T_world_cams,
                    labels.idx, labels.value)
    sampling = sampling_for(cloud, refs, cfg)
    key = jax.random.PRNGKey(cfg.seed)
    state = init_state(cloud, cfg, key)
    mesh = distributed.local_mesh(2)
    saved = {}
    for name, sharding in (("one", None), ("two", distributed.ray_sharding(mesh))):
        step = make_train_step(cfg, sampling, ray_sharding=sharding)
        params, opt, losses = state.params, state.opt_state, []
        for i in range(cfg.steps):
            params, opt, loss, _, _ = step(params, opt, data, sampling.grid,
                                           jax.random.fold_in(key, i))
            losses.append(float(loss))
        saved[f"{name}_loss"] = np.array(losses)
        saved[f"{name}_params"] = np.concatenate(
            [np.ravel(x) for x in jax.tree_util.tree_leaves(jax.device_get(params))])
        saved[f"{name}_sharded"] = np.array(sharding is not None and len(
            jax.tree_util.tree_leaves(params)[0].sharding.device_set) == 2)
    np.savez(out / "train.npz", **saved)


def run_process(out: Path, pid: int) -> None:
    import os

    from jaxloc import distributed
    from jaxloc import eval as jeval

    distributed.initialize(f"localhost:{os.environ['JAXLOC_TEST_PORT']}", 2, pid)
    scene, nmap, ex = tiny_scene()
    cfg, rcfg = configs(False)
    jeval.evaluate(scene, nmap, ex, jeval.process_out_dir(out / "mp"), cfg, rcfg,
                   progress=False, mesh=distributed.local_mesh(1), batch_size=2)


if __name__ == "__main__":
    mode, out = sys.argv[1], Path(sys.argv[2])
    if mode == "eval":
        run_eval(out, refine=len(sys.argv) > 3)
    elif mode == "train":
        run_train(out)
    else:
        run_process(out, int(sys.argv[3]))
