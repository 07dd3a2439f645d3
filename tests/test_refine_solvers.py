"""The refinement's other solvers, its robust-loss ablation and its flags on tests/test_refine.py's
textured plane (slow: each configuration compiles a refinement program of its own). A file of
their own so that pytest-xdist's ``--dist loadfile`` can run them beside the rest of
tests/test_refine.py: they share no compiled program with it."""

import dataclasses

import jax
import jax.numpy as jnp
import pytest

from jaxloc.geometry import pose_error
from jaxloc.refine import STATUS_REFINED, refine_pose

from test_refine import _SMALL_PLANE_T_M, CAMERA, CONFIG, _perturb, plane_case  # noqa: F401


@pytest.mark.slow
def test_backends_and_ablations_agree_on_the_plane(plane_case):
    render_fn, query, T_gt = plane_case
    T_init = _perturb(T_gt, 0.03, 1.0, seed=6)
    errors = {}
    for solver in ("lm", "jaxopt_lm", "gauss_newton", "adam", "photometric"):
        cfg = dataclasses.replace(CONFIG, solver=solver, num_pixels=1024, pyramid_sigmas=())
        res = refine_pose(render_fn, query, CAMERA, T_init, cfg, jax.random.PRNGKey(0))
        errors[solver] = float(pose_error(jnp.asarray(T_gt), res.T_world_cam)[0])
    assert max(errors.values()) < 5e-3, errors  # all improve on the 3 cm start
    assert abs(errors["lm"] - errors["jaxopt_lm"]) < 5e-4, errors
    huber = dataclasses.replace(CONFIG, robust_loss="huber", num_pixels=1024, pyramid_sigmas=())
    res = refine_pose(render_fn, query, CAMERA, T_init, huber, jax.random.PRNGKey(0))
    assert float(pose_error(jnp.asarray(T_gt), res.T_world_cam)[0]) < 5e-3


@pytest.mark.slow
def test_no_depth_mask_flag_and_rerender_run(plane_case):
    render_fn, query, T_gt = plane_case
    T_init = _perturb(T_gt, 0.03, 1.0, seed=8)
    for cfg in (dataclasses.replace(CONFIG, depth_mask=False, pyramid_sigmas=()),
                dataclasses.replace(CONFIG, rerenders=2, sampling="gradient", pyramid_sigmas=())):
        res = refine_pose(render_fn, query, CAMERA, T_init, cfg)
        assert int(res.status) == STATUS_REFINED
        assert float(pose_error(jnp.asarray(T_gt), res.T_world_cam)[0]) < _SMALL_PLANE_T_M
