"""The jaxtyping checker is live under pytest: a wrongly shaped or typed argument raises.

pyproject.toml's addopts pass `--jaxtyping-packages=jaxloc,beartype...`; without it these
calls would broadcast or run and the tests would fail.
"""

import jax.numpy as jnp
import pytest
from jaxtyping import TypeCheckError

from jaxloc import geometry as g


def test_wrong_trailing_dim_raises():
    """make_pose wants R: "... 3 3"; a 3x4 matrix must be refused at the call."""
    with pytest.raises(TypeCheckError):
        g.make_pose(jnp.zeros((3, 4)), jnp.zeros(3))


def test_inconsistent_named_dim_raises():
    """transform_points binds n to x_b's rows; the return would agree, so give it a 4x3 pose."""
    with pytest.raises(TypeCheckError):
        g.transform_points(jnp.eye(4)[:3], jnp.zeros((5, 3)))


def test_wrong_dtype_raises():
    """so3_exp wants Float; an integer array is refused rather than silently promoted."""
    with pytest.raises(TypeCheckError):
        g.so3_exp(jnp.zeros(3, dtype=jnp.int32))


def test_correct_call_passes():
    T = g.make_pose(jnp.eye(3), jnp.ones(3))
    assert T.shape == (4, 4)
