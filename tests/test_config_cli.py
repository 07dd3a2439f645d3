"""Flags generated from config dataclasses: help from attribute docstrings, range-checked
types, a flag left out keeps the preset's value."""

import argparse
import dataclasses

import pytest

from jaxloc.cli import nonneg_int
from jaxloc.config_cli import add_config_args, attribute_docs, config_from_args
from jaxloc.configs import TrainConfig, get_preset

FIELDS = ("steps", "rays_per_step", "lr_mlp")


def _parser():
    p = argparse.ArgumentParser()
    add_config_args(p, TrainConfig, FIELDS, types={"steps": nonneg_int})
    return p


def test_attribute_docs_are_the_field_docstrings():
    docs = attribute_docs(TrainConfig)
    assert docs["rays_per_step"] == "Random rays per step, drawn uniformly over all training pixels."
    assert "points" not in docs          # a field without a docstring has none
    assert set(docs) <= {f.name for f in dataclasses.fields(TrainConfig)}


def test_given_flags_replace_and_others_keep_the_preset():
    paper = get_preset("paper")
    args = _parser().parse_args(["--steps", "7", "--lr-mlp", "0.25"])
    assert config_from_args(paper, args, FIELDS) == dataclasses.replace(paper, steps=7,
                                                                       lr_mlp=0.25)
    assert config_from_args(paper, _parser().parse_args([]), FIELDS) == paper
    assert _parser().parse_args(["--steps", "0"]).steps == 0      # nonneg_int override


@pytest.mark.parametrize("argv", [["--steps", "-5"], ["--rays-per-step", "0"],
                                  ["--lr-mlp", "-1e-3"], ["--lr-mlp", "nan"], ["--steps", "2.5"]])
def test_out_of_range_values_are_rejected(argv, capsys):
    with pytest.raises(SystemExit):
        _parser().parse_args(argv)
    err = capsys.readouterr().err
    assert "expected" in err or "is not" in err


def test_help_is_the_docstring():
    text = _parser().format_help()
    assert "Random rays per step" in text and "--rays-per-step" in text


def test_unknown_field_and_unsupported_type_are_refused():
    with pytest.raises(ValueError, match="no field"):
        add_config_args(argparse.ArgumentParser(), TrainConfig, ("stepz",))
    with pytest.raises(TypeError, match="no flag type"):
        add_config_args(argparse.ArgumentParser(), TrainConfig, ("points",))
