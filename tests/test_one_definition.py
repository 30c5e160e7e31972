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
    from learning.gradient import Logits
    from hhmm_jax.counts import Counts
    assert Logits._fields == Counts._fields == CPT_FIELDS          # logits and counts of the same tables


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


def test_one_flat_spec_serves_the_hmm_comparisons_and_the_uci_study():
    from experiments import uci
    from learning.flat import flat_spec
    assert not hasattr(uci, "flat_spec")
    one, two = flat_spec(3), flat_spec(4, ("fx", "fy"))
    assert [c.name for c in one.failure_types[0].channels] == ["y"] and one.n_symbols_max == 3
    assert [c.name for c in two.failure_types[0].channels] == ["fx", "fy"] and two.n_symbols_max == 4
    assert two.n_channels == 2 and two.groups == one.groups


def test_the_reference_workload_draws_its_plans_with_reference_structure():
    import jax
    import numpy as np
    key = jax.random.key(0)
    batch = sampling.reference_workload(key, 3, T=32, K=8, M=5)
    structure = sampling.reference_structure(sampling.host_rng(jax.random.split(key)[0]), 3, T=32, K=8, M=5)
    for f in ("step_action", "action_type", "action_object", "action_end", "model_group", "active"):
        np.testing.assert_array_equal(np.asarray(getattr(batch, f)), np.asarray(getattr(structure, f)), err_msg=f)
    with pytest.raises(ValueError, match="M:"):
        sampling.reference_structure(np.random.default_rng(0), 1, M=3)


def test_package_sources_carry_no_device_speeds_or_dated_runs():
    import re
    pattern = re.compile(r"H100|H200|A100|plans/s|\d(\.\d+)?x (faster|slower)|% (faster|slower)|\b20\d\d-\d\d-\d\d\b")
    hits = [f"{f.relative_to(ROOT).as_posix()}:{i}" for d in PACKAGES for f in sorted((ROOT / d).glob("*.py"))
            if f.relative_to(ROOT).as_posix() not in NOT_YET
            for i, line in enumerate(f.read_text(encoding="utf-8").splitlines(), 1) if pattern.search(line)]
    assert hits == [], f"speeds and device figures belong in docs/benchmarks.md: {hits}"
