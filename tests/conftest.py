"""Shared fixtures: short-horizon environments and compiled functions, built once per session;
compiled programs kept between sessions in .jax_cache/ (QDJAX_TEST_CACHE=0 turns that off);
the XLA flags of tests/xla_flags.py (no LLVM optimisation: the suite is compile-bound)."""
from __future__ import annotations

import os
from pathlib import Path

import xla_flags  # noqa: I001 (before jax starts its backend)

xla_flags.apply()

import jax  # noqa: E402
import pytest  # noqa: E402

import envs  # noqa: E402

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"

if os.environ.get("QDJAX_TEST_CACHE", "1") != "0":
    # JAX's persistent cache: a second `make test` loads most programs instead of compiling them
    # (the suite spends most of its time compiling). Keyed by the program, so never stale.
    jax.config.update("jax_compilation_cache_dir", str(Path(__file__).resolve().parents[1] / ".jax_cache"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def shared_file(name: str) -> Path:
    """A file of ../shared/data, or skip the test (a user's clone has no ../shared)."""
    path = SHARED_DATA / name
    if not path.exists():
        pytest.skip(f"{path} not available (../shared is not part of the repository)")
    return path


@pytest.fixture(scope="session")
def short_maze():
    """HardMaze with a 200-step horizon: the same physics, a tenth of the cost."""
    return envs.make_env("hardmaze", episode_length=200)


@pytest.fixture(scope="session", autouse=True)
def _cpu_only():
    # Tests are CPU-sized; keep accidental GPU runs deterministic in the same way.
    jax.config.update("jax_default_matmul_precision", "highest")
    yield


# The long integration tests (seconds measured on the 2-core CI machine under load, 2026-12-15),
# run by `make test-slow` and CI rather than by `make test`; each test file says what they check.
SLOW_TESTS = {
    "test_sharding.py": None,  # every test: 4 forced devices in a child process (~130 s to compile)
    "test_serene.py::test_run_spends_the_budget_exactly_for_every_scheduler": 69,
    "test_serene.py::test_one_emitter_at_a_time_with_e1_and_several_with_e4": 46,
    "test_serene.py::test_vmap_over_seeds_equals_separate_runs": 42,
    "test_serene.py::test_emitters_climb_to_the_centre_of_a_reward_area": 36,
    "test_serene.py::test_without_reward_serene_is_ns_generation_for_generation": 35,
    "test_taxons_registry.py::test_taxons_stax_tiny_run_trains_after_chunks_1_and_3": 50,
    "test_taxons_registry.py::test_cli_applies_and_records_the_env_defaults": 24,
    "test_table_box2d.py::test_ball_pinned_between_link_and_wall_is_held_by_friction": 44,
    "test_autoencoder_fidelity.py::test_icra_taxons_layers_parameters_and_order": 42,
    "test_examples.py::test_own_task_and_ask_tell_give_the_readme_numbers": 35,
    "test_signature_descriptors.py::test_signature_searches_run_with_the_thesis_sizes": 33,
    "test_cli.py::test_every_algorithm_family_runs_on_every_env_through_the_cli[collectball]": 46,
    "test_search.py::test_ask_tell_equals_step_over_a_whole_run[serene]": 39,
    # Measured on a clean 2-core machine, 2026-12-20 (SERENE through the CLI; Curling compiled twice).
    "test_cli.py::test_reward_aware_algorithms_write_their_plots_and_summary[serene]": 19,
    "test_table.py::test_determinism": 13,
    # Interpret-mode table kernels (a fresh clone's CI run, 2026-12-20): the other DMP and a
    # negative control; the main suite keeps TAXONS' DMP and the rollout comparison.
    "test_table_kernel.py::test_billiard_rollout_matches_evaluate[dmp]": 18,
    "test_table_kernel.py::test_the_rollout_comparison_sees_a_contact_error": 18,
    # MJX compiles of the ant maze's step (cold cache, 2 cores, 2026-12-20); also marked in the file.
    "test_ant_maze.py::test_same_genome_same_outcome_twice": 60,
    "test_ant_maze.py::test_mjx_step_agrees_with_the_c_mujoco": 39,
    # Learned spaces (a clean 2-core machine, no other load): each compiles a whole learned search.
    "test_learned.py::test_public_api_jit_and_vmap_over_seeds": 129,
    "test_learned.py::test_stax_reencodes_everything_stored": 124,
    "test_learned.py::test_cli_writes_learned_analysis": 62,
    "test_learned.py::test_stax_with_an_untrained_ae_and_no_reward_runs": 62,
    "test_learned.py::test_stax_right_after_training_matches_fresh_encode": 61,
    "test_learned.py::test_taxons_descriptors_equal_a_fresh_encode_after_training": 57,
    "test_learned.py::test_nt_never_changes_its_autoencoder": 35,
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        file, _, name = item.nodeid.rpartition("/")[2].partition("::")
        if file in SLOW_TESTS and (SLOW_TESTS[file] is None) or f"{file}::{name}" in SLOW_TESTS:
            item.add_marker(pytest.mark.slow)
