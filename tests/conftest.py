"""Shared pytest fixtures.

`built_scenes_root` (session): a folder holding two procedural houses, `train_000` and `test_000`
(`scenes.catalog.build_scenes(root, split="all", count=1, seed=0)`), each a complete house folder
(docs/DESIGN.md) with `manifest.json` at the root. Load one with
`scenes.catalog.load_scene(built_scenes_root / "train_000")`. Treat it as read-only: copy a house
(`shutil.copytree`) before changing anything in it. Building takes well under a second.
"""

from __future__ import annotations

from pathlib import Path

import pytest

#: The houses `built_scenes_root` holds.
BUILT_SCENE_NAMES = ("test_000", "train_000")

# --- the fast subset (docs/DEVELOPING.md) ---------------------------------------------------------------
# `pytest -m "not slow"` leaves out the tests marked here; `make test` runs everything. Marked: each test
# (every parameter of it) that took >= 0.5 s (setup + call + teardown) in `pytest --durations=0`, a few
# files at a time in one process (a module fixture's cost counts to its first user). Re-measure and edit
# these lists when tests change; tests/test_markers.py checks that every entry still names a test.
#: Files whose every test is slow (the README's own-house walk-through, run as written).
SLOW_FILES = ("test_own_house.py",)
#: File -> test functions (all their parameters) that are slow.
SLOW_TESTS = {
    "test_bench_train.py": ("test_bench_train_prints_speed_phases_load_and_the_paper_ratio",),
    "test_distributed.py": (
        "test_two_ranks_end_with_identical_weights_and_averaged_gradients",
        "test_without_allreduce_the_ranks_drift_apart",
    ),
    "test_train_resume.py": ("test_resume_after_a_kill_is_bit_for_bit",),
    "test_cli.py": (
        "test_ctrl_c_in_eval_says_how_to_continue_and_exits_130",
        "test_eval_bad_input",
        "test_python_dash_m_runs_the_cli",
        "test_workers_zero_means_one_per_core_in_eval_collect_and_train",
    ),
    "test_collect.py": (
        "test_process_vector_env_passes_the_instance",
        "test_resume_after_kill_equals_uninterrupted",
        "test_sampled_dataset_layout_and_split_by_house",
    ),
    "test_column_cast.py": (
        "test_bench_worker_processes_run_and_a_dead_worker_is_an_error",
        "test_bit_identical_to_raycast_on_generated_houses",
        "test_compiled_caster_is_loaded_from_the_cache_in_a_new_process",
    ),
    "test_config.py": ("test_env_and_task_constructors_refuse_a_bad_config",),
    "test_dagger.py": (
        "test_nan_loss_stops_with_a_clear_message_and_keeps_the_last_checkpoint",
        "test_dagger_learns_the_teacher",
        "test_resume_is_bit_for_bit",
        "test_teacher_in_the_env_is_the_explorer_on_the_same_trajectory",
        "test_train_then_finetune_comm",
    ),
    "test_env.py": (
        "test_depth_backends_agree_on_a_house",
        "test_final_info_has_every_metric",
        "test_gym_make_max_episode_steps_sets_the_task_horizon",
        "test_gymnasium_env_checker_passes",
        "test_ignore_robot_probability_over_many_episodes",
        "test_same_seed_same_trajectory",
    ),
    "test_eval_episode_sets.py": (
        "test_a_folder_of_imports_defaults_to_its_imported_houses",
        "test_own_set_is_built_once_reused_and_rebuilt_when_stale",
    ),
    "test_eval_overrides.py": ("test_eval_applies_and_records_both_sources",),
    "test_eval_policies.py": (
        "test_cli_evaluates_a_trained_checkpoint",
        "test_eval_of_a_checkpoint_builds_the_env_from_the_instance_and_records_the_file",
        "test_workers_load_the_checkpoint_and_match_one_process",
    ),
    "test_eval_report.py": (
        "test_old_results_files_without_the_ci_method_still_report",
        "test_report_is_deterministic",
        "test_report_tables_have_the_right_rows",
        "test_runs_are_named_by_label_and_folder",
        "test_sections_only_for_matching_runs",
        "test_tables_explain_their_columns_and_the_ci",
        "test_undefined_metric_plots_without_error",
    ),
    "test_eval_runner.py": (
        "test_record_first_k_episodes_without_changing_rows",
        "test_a_batched_run_names_the_failed_episode_and_resumes",
        "test_a_batched_policy_runs_episodes_at_once_with_the_same_rows",
    ),
    "test_frontends.py": (
        "test_front_ends_agree_along_walls",
        "test_front_ends_agree_on_a_human_collision",
    ),
    "test_geodesic.py": (
        "test_closed_room_is_unreachable",
        "test_compiled_kernels_load_from_the_cache_in_a_new_process",
        "test_real_house_cell_edges_and_vertices_match_exact_reference",
    ),
    "test_humans.py": (
        "test_compiled_hypot_is_the_interpreters_math_hypot",
        "test_crowd_golden_digest_is_unchanged",
        "test_episodes_do_not_read_freed_memory",
    ),
    "test_jit.py": ("test_cold_cache_announces_the_compile_once_and_a_warm_one_is_silent",),
    "test_layers.py": (
        "test_no_module_imports_a_bare_folder_name",
        "test_shared_helpers_have_one_home",
    ),
    "test_learned.py": (
        "test_batched_inference_gives_each_episode_its_one_at_a_time_actions",
        "test_cli_train_and_finetune",
        "test_learned_policy_reads_its_requirements_and_is_deterministic",
        "test_view_episode_of_a_scan_checkpoint_replays_its_eval_episode",
    ),
    "test_metrics.py": ("test_oracle_on_a_real_episode_is_at_least_the_no_turning_bound",),
    "test_policies.py": (
        "test_evaluate_runs_writes_results_and_is_deterministic",
        "test_oracle_finds_and_follows_the_target",
        "test_recording_an_episode_writes_a_valid_rrd",
    ),
    "test_ppo.py": (
        "test_anchor_keeps_the_action_means_near_the_start_and_resumes",
        "test_ppo_learns_the_toy_task",
        "test_reward_normalisation_lets_the_actor_learn_at_commnavs_reward_scale",
        "test_two_ranks_train_identical_weights",
    ),
    "test_pretrain_comm.py": (
        "test_shipped_checkpoints_load_and_estimate",
        "test_cli_corrupt_checkpoint_is_one_line",
        "test_cli_pretrain_and_report",
        "test_comm_l_and_report",
        "test_pretrain_end_to_end_and_estimator",
        "test_same_seed_same_weights_and_resume_equals_uninterrupted",
        "test_text_encoder_offline_shipped_minilm",
    ),
    "test_scenes_build.py": ("test_default_build_layout_and_speed",),
    "test_scenes_large.py": ("test_bench_scenes_times_builds_and_compares_checkouts",),
    "test_scenes_real_plans.py": (
        "test_front_door_and_closed_storeroom_keep_the_house",
        "test_same_geometry_any_format_or_unit_gives_the_same_house",
    ),
    "test_step_fastpaths.py": ("test_contact_scan_matches_the_numpy_reference_at_every_substep",),
    "test_task_doc.py": ("test_every_named_code_object_exists",),
    "test_vector.py": (
        "test_every_mode_returns_the_same_layout_and_values",
        "test_gymnasium_async_baseline_matches_single_envs",
        "test_info_keys_are_all_that_travels",
        "test_make_vec_builds_the_commnav_vector_env",
        "test_process_steps_send_nothing_but_a_byte_when_no_episode_ends",
        "test_processes_carry_every_info_value_exactly",
        "test_processes_mode_without_main_guard_names_the_guard",
        "test_seed_is_honoured_in_every_mode",
        "test_sparse_info_key_has_a_mask",
        "test_vector_env_matches_single_envs",
        "test_wrapped_env_fns_pass_the_teacher_action",
    ),
    "test_verbalise.py": ("test_language_obs_never_shows_the_previous_episodes_utterance",),
    "test_verbalise_llm.py": (
        "test_auth_error_and_room_names",
        "test_bad_json_and_missing_content",
        "test_cache_hit_sends_nothing_even_with_the_server_gone",
        "test_retries_with_backoff_recover",
        "test_success_sends_the_facts_and_strips_reasoning",
        "test_timeout_retries_then_one_line_error",
        "test_verbalise_split_with_the_llm",
    ),
}


@pytest.fixture(scope="session")
def built_scenes_root(tmp_path_factory) -> Path:
    from commnav.scenes.catalog import build_scenes

    root = tmp_path_factory.mktemp("scenes")
    manifest = build_scenes(root, split="all", count=1, seed=0, workers=1, progress=False)
    assert sorted(h["name"] for h in manifest["houses"]) == list(BUILT_SCENE_NAMES)
    return root


def assert_vector_matches_singles(venv, singles, seeds, steps, check_infos=False):
    """Step a vector env and one plain env per slot in lockstep: same rewards, ends and observations.

    Finished single envs are reset by hand, as the vector env auto-resets in the same step (so the
    vector env's observation and `info_keys` values for a finished env are the new episode's first).
    `check_infos` (CommNav's own vector envs, tasks.vector): also the `info_keys` columns after reset and
    every step, and for finished episodes `final_info` (the info_keys + "metrics") and `final_obs`.
    Returns how many episodes ended, so a test can require the auto-reset path to have run."""
    import numpy as np

    keys = getattr(venv, "info_keys", ())
    obs, infos = venv.reset(seed=list(seeds))
    for i, env in enumerate(singles):
        o, info = env.reset(seed=seeds[i])
        for k in o:
            np.testing.assert_array_equal(o[k], obs[k][i])
        if check_infos:
            for k in keys:
                assert infos["_" + k][i]
                np.testing.assert_equal(infos[k][i], info[k])
    rng = np.random.default_rng(0)
    ended = 0
    for _ in range(steps):
        actions = rng.uniform(-1, 1, (len(singles), 2)).astype(np.float32)
        obs, rewards, term, trunc, infos = venv.step(actions)
        for i, env in enumerate(singles):
            o, r, te, tr, info = env.step(actions[i])
            assert (r, te, tr) == (rewards[i], term[i], trunc[i])
            if te or tr:
                ended += 1
                if check_infos:
                    final = infos["final_info"][i]
                    assert infos["_final_info"][i] and set(final) == {*keys, "metrics"}
                    np.testing.assert_equal(final["metrics"], info["episode_metrics"])
                    for k in keys:
                        np.testing.assert_equal(final[k], info[k])
                    for k in o:
                        np.testing.assert_array_equal(infos["final_obs"][i][k], o[k])
                o, info = env.reset()
            elif check_infos:
                assert infos["final_info"][i] is None and not infos["_final_info"][i]
            if check_infos:
                for k in keys:
                    np.testing.assert_equal(infos[k][i], info[k])
            for k in o:
                np.testing.assert_array_equal(o[k], obs[k][i])
    return ended


def pytest_collection_modifyitems(config, items):
    """Mark the tests of SLOW_FILES / SLOW_TESTS `slow` (registered in pyproject.toml)."""
    for item in items:
        path, _, rest = item.nodeid.partition("::")
        file = path.rsplit("/", 1)[-1]
        function = rest.split("[", 1)[0]
        if file in SLOW_FILES or function in SLOW_TESTS.get(file, ()):
            item.add_marker(pytest.mark.slow)
