"""tdterm config: each hyperparameter's default, range and doc from the one place they are
written; docs/learners.md's tables are its output."""

import dataclasses
import re
from pathlib import Path

import pytest

from helpers import tdterm
from tdterm.train.learners import PPOConfig, SACConfig, learner_config

README = Path(__file__).resolve().parent.parent / "docs" / "learners.md"  # the learners' page


@pytest.mark.parametrize("algorithm, cls", [("sac", SACConfig), ("ppo", PPOConfig)])
def test_config_lists_every_field_with_its_default_range_and_doc(algorithm, cls):
    out = tdterm("config", algorithm, check=True).stdout
    for f in dataclasses.fields(cls):
        line = next(line for line in out.splitlines() if line.split()[:1] == [f.name])
        assert f.metadata["doc"] in line
        assert f"values: {f.metadata['domain'].describe()}" in out
    assert len(re.findall(r"^  \S", out, re.M)) == len(dataclasses.fields(cls))


@pytest.mark.parametrize("algorithm", ["sac", "ppo"])
def test_the_readme_tables_are_what_tdterm_config_prints(algorithm):
    table = tdterm("config", algorithm, "--format", "markdown", check=True).stdout.strip()
    marker = f"<!-- tdterm config {algorithm} --format markdown -->\n"
    text = README.read_text()
    start = text.index(marker) + len(marker)
    assert text[start : text.index("\n<!-- end -->", start)].strip() == table


def test_a_value_out_of_range_is_refused_with_the_range_config_shows():
    shown = tdterm("config", "ppo", check=True).stdout
    with pytest.raises(ValueError, match=re.escape("PPOConfig.gamma must be a finite number in (0.0, 1.0), got 1.0")):
        learner_config("ppo", {"gamma": 1.0})
    assert "values: a finite number in (0.0, 1.0)" in shown


def test_an_unknown_algorithm_is_one_line_exit_2():
    proc = tdterm("config", "td3")
    assert proc.returncode == 2 and proc.stderr.strip() == "error: unknown algorithm 'td3'; known: ppo, sac"


def test_a_domain_says_what_it_admits_and_parses_set_values():
    """A choice holds its choices, an optional number admits None ('none' on --set); the error
    names what was expected."""
    import pytest

    from tdterm.core.hyperparameters import PRECISION, SACConfig, apply_overrides, fields_table

    assert PRECISION.admits("bf16") and not PRECISION.admits("fp16") and PRECISION.describe() == "one of 'fp32', 'bf16'"
    config = apply_overrides(SACConfig(), {"target_entropy": "none", "gamma": "0.9"})
    assert config.target_entropy is None and config.gamma == 0.9
    assert apply_overrides(SACConfig(), {"target_entropy": "-2"}).target_entropy == -2.0
    with pytest.raises(ValueError, match=r"expected a number or none"):
        apply_overrides(SACConfig(), {"target_entropy": "abc"})
    with pytest.raises(ValueError, match=r"expected a number\)"):
        apply_overrides(SACConfig(), {"gamma": "abc"})
    row = next(r for r in fields_table(SACConfig) if r["field"] == "target_entropy")
    assert row["kind"] == "float" and row["range"] == "a finite number or none"
