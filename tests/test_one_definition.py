"""Each concept is defined once (issue 15): the CPT field tuple, the per-model parameter rows, and no
pass-through functions or unused helpers in the packages."""

import ast
import inspect
from pathlib import Path

import pytest

from hhmm_jax import chain, inference, paper, params, sampling, sharding
from hhmm_jax.params import CPT_FIELDS, HHMMParams

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("hhmm_jax", "learning", "mjx_env", "experiments")
# Files of the helper moving the E-step into hhmm_jax (they still spell the tuple out; see issue 15).
NOT_YET = {"learning/stats.py", "learning/em.py", "learning/estep.py", "learning/estep_pallas.py",
           "hhmm_jax/fast.py", "hhmm_jax/fast_viterbi.py"}


def _sources(dirs=PACKAGES + ("tests", "notebooks")):
    for d in dirs:
        for f in sorted((ROOT / d).glob("*.py")):
            rel = f.relative_to(ROOT).as_posix()
            if rel not in NOT_YET and rel != "tests/test_one_definition.py":     # this file states the tuple once
                yield rel, ast.parse(f.read_text(encoding="utf-8"))


def test_the_cpt_fields_are_the_first_five_fields_of_the_params_and_of_the_per_model_rows():
    assert CPT_FIELDS == ("pi_up", "A_up", "pi_low", "A_low", "emission") == HHMMParams._fields[:5]
    assert chain.ModelParams._fields == CPT_FIELDS
    assert inference.CPT_FIELDS is CPT_FIELDS


def test_the_cpt_field_names_are_spelled_out_nowhere_else():
    state_tables = set(CPT_FIELDS[:4])
    found = []
    for rel, tree in _sources():
        for node in ast.walk(tree):
            if isinstance(node, (ast.Tuple, ast.List, ast.Set)) and node.elts \
                    and all(isinstance(e, ast.Constant) and isinstance(e.value, str) for e in node.elts) \
                    and state_tables <= {e.value for e in node.elts}:
                found.append(f"{rel}:{node.lineno}")
    assert found == [], f"use hhmm_jax.params.CPT_FIELDS (or HHMMParams._fields) instead of a literal: {found}"


def test_paper_mode_gathers_its_rows_as_the_chain_does():
    assert not hasattr(paper, "ModelTables") and not hasattr(paper, "model_tables")
    assert paper.init_carry.__annotations__["tables"] == "ModelParams"


def test_unused_and_test_only_helpers_left_the_engine():
    assert not hasattr(sharding, "replicate")
    assert not hasattr(params, "replace_group")
    from tests.helpers import replace_group
    p = replace_group(params.default_params(sampling.reference_spec()), 1, pi_up=[0.5, 0.5])
    assert list(p.pi_up[1]) == [0.5, 0.5]


def test_reference_spec_takes_no_argument_it_would_ignore():
    assert list(inspect.signature(sampling.reference_spec).parameters) == []
    with pytest.raises(TypeError):
        sampling.reference_spec(3)


def test_no_pass_through_to_the_uci_study_or_its_data_folder():
    from experiments import pipeline, uci, uci_study
    assert not hasattr(uci, "run_uci_study") and not hasattr(pipeline, "default_uci_dir")
    assert callable(uci_study.run_uci_study) and callable(uci.default_data_dir)
