"""Planted bugs: apply each one to the source, run the test meant to catch it, and revert.

`python -m tools.quality.planted_bugs [INDEX ...]` prints one line per bug, "caught" when its test fails,
and exits 1 if any bug was not caught. `--table` prints the list as the Markdown table of
docs/testing.md (a test keeps the two equal) and plants nothing. It edits files in place and
restores each one afterwards (also on Ctrl+C): run it on a clean checkout.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]  # tools/<package>/this file

# (what the bug is, file, exact text, replacement, the test that must fail)
BUGS = [
 ("swapped ppo_loss arguments (log-prob <-> entropy)", "src/algos/ppo.py",
  'return ppo_loss(dist.log_prob(batch["action"]), dist.entropy(),', 'return ppo_loss(dist.entropy(), dist.log_prob(batch["action"]),',
  "tests/algos/test_ppo.py::test_ppo_training_step_equals_the_reference_loss_and_gradient"),
 ("wrong Adam eps", "src/algos/ppo.py", "lr=a.lr, eps=a.adam_eps)", "lr=a.lr, eps=1e-8)",
  "tests/algos/test_ppo.py::test_optimizer_settings_are_read_back_from_the_built_objects"),
 ("dropped AMSGrad (A2C)", "src/algos/a2c.py", "eps=a.adam_eps, amsgrad=a.amsgrad)", "eps=a.adam_eps)",
  "tests/algos/test_ppo.py::test_optimizer_settings_are_read_back_from_the_built_objects"),
 ("dropped gradient clip", "src/run/trainer.py", "else cfg.algo.max_grad_norm,", "else None,",
  "tests/algos/test_ppo.py::test_optimizer_settings_are_read_back_from_the_built_objects"),
 ("A2C value term with a mean over steps instead of SAVN's sum", "src/algos/losses.py",
  "    per_worker = lambda x: x.sum(0).mean()  # noqa: E731", "    per_worker = lambda x: x.mean()  # noqa: E731",
  "tests/algos/test_ppo.py::test_a2c_training_step_equals_savns_loss_written_out"),
 ("normalized reward fed as prev_reward", "src/rollout/collector.py",
  "            s.reward[t] = normalizer(reward, runner.carry.first) if normalizer is not None else reward\n",
  "            s.reward[t] = normalizer(reward, runner.carry.first) if normalizer is not None else reward\n            runner.carry.prev_reward = s.reward[t].clone()\n",
  "tests/rollout/test_datamodule.py::test_rl2_rollout_carries_previous_action_and_raw_reward_and_normalizes_the_reward"),
 ("reward normalization skipped inside the rollout", "src/rollout/collector.py",
  "s.reward[t] = normalizer(reward, runner.carry.first) if normalizer is not None else reward", "s.reward[t] = reward",
  "tests/rollout/test_datamodule.py::test_rl2_rollout_carries_previous_action_and_raw_reward_and_normalizes_the_reward"),
 ("no reshuffle between epochs", "src/algos/ppo.py", "yield from torch.randperm(num_envs).chunk(", "yield from torch.arange(num_envs).chunk(",
  "tests/rollout/test_datamodule.py::test_the_iterable_collects_once_and_yields_every_env_once_per_epoch"),
 ("a rollout collected before every minibatch", "src/rollout/datamodule.py",
  "        yield from dm.learner.minibatches(dm.storage)\n",
  "        for batch in dm.learner.minibatches(dm.storage):\n            dm.collect(dm.learner.agent)\n            yield batch\n",
  "tests/rollout/test_datamodule.py::test_the_iterable_collects_once_and_yields_every_env_once_per_epoch"),
 ("the first N episodes instead of N per env", "src/rollout/evaluation.py",
  "                if done_count[ep[\"env\"]] < quota[ep[\"env\"]]:\n                    episodes.append(ep)",
  "                if len(episodes) < quota.sum():\n                    episodes.append(ep)",
  "tests/rollout/test_evaluation.py::test_every_env_contributes_the_same_number_of_episodes"),
 ("test split drawn from the training levels", "src/envs/procgen.py",
  "start = env.test_start_level if env.test_start_level is not None \\\n                else env.start_level + env.num_levels",
  "start = env.start_level",
  "tests/rollout/test_evaluation.py::test_procgen_test_levels_lie_outside_the_training_range"),
 ("KL measured against the new policy's own logits", "src/diagnostics/kl.py",
  'return kl_old_new(s.extras["logits"][:, idx].to(device), new_logits)', 'return kl_old_new(new_logits, new_logits)',
  "tests/diagnostics/test_kl_variance.py::test_kl_is_zero_before_any_update_and_exact_after_a_known_policy_change"),
 ("value error on the lambda-return", "src/diagnostics/variance.py", "s.next_first, pl_module.cfg.algo.gamma, 1.0)", "s.next_first, pl_module.cfg.algo.gamma, 0.95)",
  "tests/diagnostics/test_kl_variance.py::test_advantage_variance_and_value_error_recomputed_from_the_storage"),
 ("prediction error against Q instead of V", "src/diagnostics/true_values.py",
  'variance_decomposition(q_t, est["v"], est["v_hat"])', 'variance_decomposition(q_t, q_t, est["v_hat"])',
  "tests/diagnostics/test_true_values.py::test_measurement_matches_an_independent_recomputation"),
 ("benchmark counts the env step as inference", "tools/benchmarks/loop.py",
  'self.updates.append({"wall": wall, "env": rollout.env_seconds,', 'self.updates.append({"wall": wall, "env": 0.0,',
  "tests/tools/test_benchmark.py::test_the_timer_puts_planted_delays_in_their_own_parts"),
 ("weights not loaded (strict=False into a fresh agent, keys renamed)", "src/run/checkpoints.py",
  "        agent.load_state_dict(weights)", "        agent.load_state_dict({}, strict=False)",
  "tests/run/test_checkpoints.py::test_good_checkpoint_loads_safely_with_rng_and_run"),
 ("a resume that starts from other weights than the checkpoint's", "src/algos/base.py",
  "    def on_load_checkpoint(self, checkpoint: dict) -> None:\n",
  "    def on_load_checkpoint(self, checkpoint: dict) -> None:\n        checkpoint['state_dict'] = {k: v * 0.5 for k, v in checkpoint['state_dict'].items()}\n",
  "tests/run/test_resume.py::test_resume_continues_the_same_run_without_gap_or_duplicate"),
 ("parameter check against the rank's own copy", "src/runtime/distributed.py",
  "    return torch.stack([(g - gathered[0]).abs().max() for g in gathered]).max()", "    return (flat - flat).abs().max()",
  "tests/runtime/test_distributed.py::test_distributed_helpers_on_two_real_ranks"),
 ("an empty rank counted with weight 1", "src/runtime/distributed.py",
  "                metric.update(torch.zeros(1, device=device), weight=0.0)", "                metric.update(torch.zeros(1, device=device), weight=1.0)",
  "tests/runtime/test_distributed.py::test_distributed_helpers_on_two_real_ranks"),
 ("no per-rank offset in reseed_per_rank", "src/runtime/distributed.py", "    torch.manual_seed(base + rank)", "    torch.manual_seed(base)",
  "tests/runtime/test_distributed.py::test_distributed_helpers_on_two_real_ranks"),
 ("progress bar off by default", "src/config/schema.py", "    progress_bar: bool = True", "    progress_bar: bool = False",
  "tests/test_train.py::test_default_settings_run_bar_periodic_checkpoints_and_tracking_uri_from_the_environment"),
 ("MLFLOW_TRACKING_URI ignored", "src/runtime/tracking.py", '    return os.environ.get("MLFLOW_TRACKING_URI") or DEFAULT_TRACKING_URI', "    return DEFAULT_TRACKING_URI",
  "tests/test_train.py::test_default_settings_run_bar_periodic_checkpoints_and_tracking_uri_from_the_environment"),
 ("periodic checkpoints never written", "src/run/trainer.py", 'filename="update{epoch:05d}", every_n_epochs=every,', 'filename="update{epoch:05d}", every_n_epochs=10**6,',
  "tests/test_train.py::test_default_settings_run_bar_periodic_checkpoints_and_tracking_uri_from_the_environment"),
 ("tool_run leaves a failed run RUNNING", "src/runtime/tracking.py", '        client.set_terminated(run_id, "FAILED")\n', "",
  "tests/runtime/test_tracking.py::test_tool_run_finishes_or_fails_with_its_block"),
 ("a signal before fit is ignored", "src/runtime/faults.py", "        self.guard.request_stop()\n        if trainer.received_sigterm:", "        if False:",
  "tests/runtime/test_faults.py::test_a_signal_before_fit_starts_stops_at_its_start_with_a_killed_run"),
 ("worker gradients not copied to the shared parameters", "src/algos/a3c.py",
  "            shared.grad = local.grad", "            shared.grad = None",
  "tests/algos/test_a3c_processes.py::test_two_workers_update_one_shared_parameter_set_and_optimizer"),
 ("worker never syncs its local weights from the shared ones", "src/algos/a3c.py",
  "        self.agent.load_state_dict(self.shared.state_dict())  # sync with the shared weights", "        pass",
  "tests/algos/test_a3c.py::test_the_loss_replays_the_acting_steps_exactly"),
 ("the loss replay starts from a zero state instead of the rollout's", "src/algos/a3c.py",
  'batch["first"], batch.get("state"),\n', 'batch["first"], None,\n',
  "tests/algos/test_a3c.py::test_the_loss_replays_the_acting_steps_exactly"),
 ("LSTM input-weight gradient dropped", "src/models/stepwise_lstm.py",
  "        return g.t() @ x, None", "        return torch.zeros_like(g.t() @ x), None",
  "tests/models/test_stepwise_lstm.py::test_values_and_gradients_equal_lstmcell_across_an_episode_cut"),
 ("a first-order meta-gradient (inner steps without create_graph)", "src/models/savn.py",
  "sgd_step(self.params[b], self.names, loss, self.lr, create_graph=self.meta)",
  "sgd_step(self.params[b], self.names, loss, self.lr, create_graph=False)",
  "tests/models/test_savn_agent.py::test_the_meta_gradient_matches_finite_differences_through_one_inner_step"),
 ("the inner step adapts the learned loss's own parameters", "src/models/savn.py",
  "if not n.startswith(LEARNED)]", "if True]",
  "tests/models/test_savn_agent.py::test_one_inner_step_is_the_hand_computed_sgd_step_and_leaves_the_learned_loss_alone"),
 ("the learned loss pads on the right (not causal)", "src/models/savn.py",
  "F.pad(x, ((self.kernel_size - 1) * conv.dilation[0], 0))", "F.pad(x, (0, (self.kernel_size - 1) * conv.dilation[0]))",
  "tests/models/test_savn_agent.py::test_one_inner_step_is_the_hand_computed_sgd_step_and_leaves_the_learned_loss_alone"),
 ("the learned loss's rows carry the reward", "src/models/savn.py",
  "self.rows[b].append(torch.cat([h[i], p[i]]))", "self.rows[b].append(torch.cat([h[i], p[i] + prev_reward[0, b]]))",
  "tests/models/test_savn_agent.py::test_the_learned_loss_takes_no_reward_input"),
 ("evaluation cuts an adapting env's recurrence at every step", "src/models/savn.py",
  "        if self.own[b] is None or self.cut[b]:", "        if True:",
  "tests/models/test_savn_agent.py::test_one_inner_step_is_the_hand_computed_sgd_step_and_leaves_the_learned_loss_alone"),
 ("evaluation batches the adapting envs (their graphs tied together)", "src/models/savn.py",
  "            runs = [([b], True, self._own_state(b, state)) for b in range(B) if self.adapts(b)]",
  "            runs = [([b for b in range(B) if self.adapts(b)], True, state)] if any(map(self.adapts, range(B))) else []",
  "tests/models/test_savn_agent.py::test_a_batch_of_envs_adapts_each_env_as_if_it_ran_alone"),
 ("the SAVN worker acts without the meta graph", "src/algos/savn.py",
  "policy = self.agent.episode_policy(meta=True)", "policy = self.agent.episode_policy(meta=False)",
  "tests/algos/test_savn.py::test_a_rollout_is_one_episode_whose_meta_update_trains_the_learned_loss"),
 ("the KL diagnostic compares with the unadapted agent", "src/diagnostics/kl.py",
  'if hasattr(agent, "episode_policy"):', "if False:",
  "tests/algos/test_savn.py::test_the_kl_diagnostic_replays_the_adapted_acting_policy"),
 ("SPL over the shortest path in actions (L / P, not SAVN's states L + 1)", "src/envs/nav_metrics.py",
  "best = torch.as_tensor(shortest_path, dtype=torch.float64) + 1", "best = torch.as_tensor(shortest_path, dtype=torch.float64)",
  "tests/envs/test_nav_metrics.py::test_an_optimal_agent_scores_one_and_two_extra_moves_score_l_plus_1_over_l_plus_3"),
 ("the L >= 5 bucket needs 5 actions (SAVN: 5 states)", "src/envs/nav_metrics.py",
  "return shortest_path + 1 >= min_states", "return shortest_path >= min_states",
  "tests/envs/test_nav_metrics.py::test_the_long_bucket_starts_at_a_shortest_path_of_four_actions"),
 ("the A3C replay draws new dropout masks", "src/algos/a3c.py",
  "batch.get(\"state\"),\n                         **replay_inputs(batch))", "batch.get(\"state\"))",
  "tests/algos/test_a3c.py::test_the_loss_replays_the_acting_steps_exactly"),
 ("every eval env plays the fixed list from its start", "src/envs/navigation.py",
  "mine[i::self.num_envs] if len(mine[i::self.num_envs])", "mine[0::self.num_envs] if len(mine[i::self.num_envs])",
  "tests/envs/test_nav_episodes.py::test_each_env_plays_its_share_of_the_list_in_order"),
 ("model selection takes the last checkpoint", "src/evaluate.py",
  'if c["val"]["eval/val/success"] > (best["val"]["eval/val/success"] if best else 0.0):', 'if True:',
  "tests/test_evaluate.py::test_best_of_picks_the_best_val_checkpoint_and_reports_it_on_test"),
 ("parameters without a gradient hand Adam None (SAVN: zeros)", "src/algos/a3c.py",
  "shared.grad = local.grad if local.grad is not None else torch.zeros_like(shared)", "shared.grad = local.grad",
  "tests/algos/test_savn.py::test_a_rollout_is_one_episode_whose_meta_update_trains_the_learned_loss"),
 ("SAVN's meta-gradient clipped at A3C's 100", "src/algos/a3c.py",
  "torch.nn.utils.clip_grad_norm_(self.agent.parameters(), self.cfg.algo.max_grad_norm)",
  "torch.nn.utils.clip_grad_norm_(self.agent.parameters(), 100.0)",
  "tests/algos/test_savn.py::test_the_meta_gradient_is_not_clipped_and_a3cs_gradient_is"),
 ("training starts at either horizon (SAVN: 0)", "src/envs/navigation.py",
  "level = np.array([nm.parse_state(key)[3] == 0 for key in sc.states])", "level = np.ones(len(sc.states), dtype=bool)",
  "tests/envs/test_navigation.py::test_shortest_paths_are_bfs_distances_to_seeing_states"),
 ("targets drawn uniformly over classes (SAVN: by instance)", "src/envs/navigation.py",
  "if nm.object_class(oid) == c and len(where))", "if nm.object_class(oid) == c and len(where)) * 0 + [k]",
  "tests/envs/test_navigation.py::test_targets_are_drawn_by_instance_and_room_types_in_turn"),
 ("A3C: returns and advantages swapped", "src/rollout/collector.py",
  "        s.advantages.copy_(advantages)  # into the (preallocated) storage\n        s.returns.copy_(returns)",
  "        s.advantages.copy_(returns)\n        s.returns.copy_(advantages)", "tests/algos/test_a3c.py::test_a_worker_update_equals_a_hand_computation"),
 ("A3C: the value and entropy coefficients swapped", "src/algos/a3c.py",
  "batch[\"advantages\"], batch[\"returns\"], a.ent_coef, a.vf_coef)",
  "batch[\"advantages\"], batch[\"returns\"], a.vf_coef, a.ent_coef)", "tests/algos/test_a3c.py::test_a_worker_update_equals_a_hand_computation"),
 ("A3C: next_value = 0 on a segment cut mid-episode", "src/rollout/collector.py",
  "next_value = torch.zeros(s.num_envs) if ended else runner.bootstrap().value",
  "next_value = torch.zeros(s.num_envs) if cut_at_episode_end else runner.bootstrap().value", "tests/algos/test_a3c.py::test_a_worker_update_equals_a_hand_computation"),
 ("A3C: no gradient clip", "src/algos/a3c.py",
  "torch.nn.utils.clip_grad_norm_(self.agent.parameters(), self.cfg.algo.max_grad_norm)",
  "torch.nn.utils.clip_grad_norm_(self.agent.parameters(), float(\"inf\"))", "tests/algos/test_a3c.py::test_a_worker_update_equals_a_hand_computation"),
 ("SharedAdam without AMSGrad", "src/algos/shared_adam.py",
  "super().__init__(params, lr=lr, eps=eps, amsgrad=amsgrad, betas=(0.9, 0.999), fused=True)",
  "super().__init__(params, lr=lr, eps=eps, amsgrad=False, betas=(0.9, 0.999), fused=True)", "tests/algos/test_a3c.py::test_a_worker_update_equals_a_hand_computation"),
 ("SAVN: a new episode in the same env keeps the adapted weights", "src/models/savn.py",
  "self.params[b], self.rows[b], self.inner[b], self.cut[b], self.own[b] = self.theta0, [], 0, True, None",
  "self.params[b], self.rows[b], self.inner[b], self.cut[b], self.own[b] = self.params[b], [], 0, True, None",
  "tests/models/test_savn_agent.py::test_two_episodes_adapt_once_each_and_the_second_starts_from_theta0"),
 ("SAVN: an env past gradient_limit acts with theta_0", "src/models/savn.py",
  "out = self._forward(self.params[idx[0]], idx,", "out = self._forward(self.params[idx[0]] if grad else self.theta0, idx,",
  "tests/models/test_savn_agent.py::test_two_episodes_adapt_once_each_and_the_second_starts_from_theta0"),
 ("SAVN: the meta-loss's value term detached", "src/algos/savn.py",
  "terms = a2c_loss(stack([o.logprob for o in outs]), stack(entropy), stack([o.value for o in outs]),",
  "terms = a2c_loss(stack([o.logprob for o in outs]), stack(entropy), stack([o.value for o in outs]).detach(),", "tests/algos/test_savn.py::test_the_meta_gradient_equals_an_independent_replay_of_the_episode"),
 ("SAVN: the worker's inner steps first-order", "src/models/savn.py",
  "return AdaptingPolicy(self, self.adapt_every, self.gradient_limit, self.inner_lr, meta)",
  "return AdaptingPolicy(self, self.adapt_every, self.gradient_limit, self.inner_lr, False)", "tests/algos/test_savn.py::test_the_meta_gradient_equals_an_independent_replay_of_the_episode"),
 ("memory: SAVN's inner-step copies left out", "src/run/memory.py",
  "per_worker = 2 + (2 * s.adapt_every * s.gradient_limit if algo.adapts else 0)", "per_worker = 2",
  "tests/run/test_memory.py::test_savns_inner_step_copies_are_within_3x_of_a_measured_peak"),
 ("memory: activations of one sample, not of a minibatch", "src/run/memory.py",
  "activations = 2 * 4 * samples * elems", "activations = 2 * 4 * elems",
  "tests/run/test_memory.py::test_the_activation_estimate_is_within_3x_of_what_autograd_saves"),
 ("A3C: every worker plays rank 0's levels", "src/algos/a3c.py",
  "self.env = make_env(cfg, \"train\", num_envs=1, seed_offset=rank)", "self.env = make_env(cfg, \"train\", num_envs=1, seed_offset=0)",
  "tests/algos/test_a3c.py::test_worker_seeds_give_each_rank_its_own_levels_and_a_rank_the_same_ones_again"),
 ("a reported segment loses its initial state", "src/rollout/storage.py",
  "\"init_state\": None if self.init_state is None else tuple(np_(x) for x in self.init_state)}",
  "\"init_state\": None}",
  "tests/rollout/test_storage.py::test_a_segment_survives_the_trip_between_processes_field_by_field"),
 ("SharedAdam's restored state not shared again", "src/algos/shared_adam.py",
  "        super().load_state_dict(state_dict)\n        self.share_memory()",
  "        super().load_state_dict(state_dict)",
  "tests/algos/test_a3c.py::test_the_shared_optimizer_state_and_the_step_count_survive_a_checkpoint"),
 ("progress: A3C's percentage over updates of unknown length", "src/runtime/progress.py",
  "and math.isfinite(per_update) and per_update > 0:", "and per_update > 0:",
  "tests/runtime/test_progress.py::test_a3c_progress_counts_env_steps_when_lightning_sees_no_length"),
 ("sweep: a cell resumes a checkpoint it cannot read", "src/sweep_cell.py",
  "    try:\n        plan_resume(str(Path(folder) / \"last.ckpt\"))\n    except ConfigError as exc:",
  "    try:\n        pass\n    except ConfigError as exc:",
  "tests/test_sweep.py::test_a_killed_cell_with_a_truncated_checkpoint_is_rerun_from_scratch"),
 ("sweep: SLURM's time-limit hook requeues without stopping the training", "src/sweep_cell.py",
  "            self._proc.send_signal(signal.SIGTERM)\n            if not _exited(self._proc, STOP_GRACE_S):",
  "            if not _exited(self._proc, STOP_GRACE_S):",
  "tests/test_sweep.py::test_slurms_time_limit_signal_stops_the_cell_and_its_resubmission_resumes_it"),
 ("sweep: every local cell takes all the cores", "src/sweep.py",
  "return [f\"{key}={max(1, cores // jobs)}\"", "return [f\"{key}={max(1, cores)}\"",
  "tests/test_sweep.py::test_cells_sharing_a_machine_split_its_cores_exactly"),
 ("SharedAdam with torch's default eps", "src/algos/shared_adam.py",
  "super().__init__(params, lr=lr, eps=eps, amsgrad=amsgrad, betas=(0.9, 0.999), fused=True)",
  "super().__init__(params, lr=lr, eps=1e-8, amsgrad=amsgrad, betas=(0.9, 0.999), fused=True)", "tests/algos/test_a3c.py::test_a_worker_update_equals_a_hand_computation"),
 ("workers: pause returns when the first worker is idle, not every one", "src/rollout/workers.py",
  "        while len(idle) < len(self.procs):\n", "        while not idle:\n",
  "tests/algos/test_a3c_processes.py::test_two_workers_update_one_shared_parameter_set_and_optimizer"),
 ("workers: a dead worker noticed only when no other worker reports", "src/rollout/workers.py",
  "        if now - self._checked > POLL_S:\n", "        if False:\n",
  "tests/algos/test_a3c_processes.py::test_a_worker_killed_while_paused_neither_hangs_the_pool_nor_leaves_a_process"),
 ("model selection keeps the later of tied checkpoints (SAVN: the earliest)", "src/evaluate.py",
  'if c["val"]["eval/val/success"] > (best["val"]["eval/val/success"] if best else 0.0):',
  'if c["val"]["eval/val/success"] >= (best["val"]["eval/val/success"] if best else 0.0):',
  "tests/test_evaluate.py::test_best_of_picks_the_best_val_checkpoint_and_reports_it_on_test"),
 ("the shared Adam adds eps after the bias correction (SAVN: before)", "src/algos/shared_adam.py",
  'if self.eps_placement == "before_correction":', "if False:",
  "tests/algos/test_shared_adam.py::test_two_workers_stepping_the_shared_state_follow_savns_formula"),
 ("the feed-forward agent's step minibatches in rollout order, not shuffled (cleanrl: shuffled)", "src/algos/ppo.py",
  "torch.randperm(storage.num_steps * storage.num_envs)", "torch.arange(storage.num_steps * storage.num_envs)",
  "tests/algos/test_ppo.py::test_feed_forward_minibatches_are_single_steps_shuffled_over_the_rollout_and_recurrent_ones_whole_envs"),
 ("trainer.compile=auto keeps the slower of eager and compiled", "src/run/compile_choice.py",
  'faster = seconds["compiled"] < seconds["eager"]', 'faster = seconds["compiled"] > seconds["eager"]',
  "tests/run/test_compile_choice.py::test_auto_takes_the_faster_of_eager_and_compiled_per_update"),
 ("precision auto without AVX-512 BF16 (bf16 only with AMX)", "src/precision.py",
  'NATIVE_BF16_FLAGS = ("amx_bf16", "avx512_bf16")', 'NATIVE_BF16_FLAGS = ("amx_bf16",)',
  "tests/test_precision.py::test_auto_on_cpu_follows_native_bf16_and_explicit_values_pass_through"),
 ("a sweep's one-cell job validates every cell (minutes for the regime map's 240)", "src/sweep.py",
  "for i in range(len(self.cells)) if only is None else [only]:", "for i in range(len(self.cells)):",
  "tests/test_sweep.py::test_one_cells_job_validates_its_own_cell_and_the_launch_validates_them_all"),
 ("the multi-scene env of one level (true values) drops the run's goal layout", "src/envs/multiscene.py",
  "cue_delay=m.cue_delay, cue_noise=m.cue_noise, reward_noise=m.reward_noise,\n                   goal_layout=m.goal_layout)",
  "cue_delay=m.cue_delay, cue_noise=m.cue_noise, reward_noise=m.reward_noise)",
  "tests/envs/test_multiscene.py::test_one_levels_env_has_every_setting_of_the_run"),
 ("the memory preflight leaves out what a step keeps of the agent's output", "src/run/memory.py",
  "    for name, value in kept.items():\n        storage.store_extra(", "    for name, value in {}.items():\n        storage.store_extra(",
  "tests/run/test_memory.py::test_storage_and_parameters_match_what_a_run_allocates"),
 ("the bf16 note also where bf16 is emulated", "src/run/bf16_note.py",
  'cfg.trainer.precision != "32-true" or on_cuda(cfg.trainer.accelerator) or flag is None:',
  'cfg.trainer.precision != "32-true" or on_cuda(cfg.trainer.accelerator):',
  "tests/run/test_bf16_note.py::test_no_note_where_bf16_is_emulated_already_chosen_on_cuda_or_without_a_conv_trunk"),
 ("the family table: navigation reports returns only (no success, SPL)", "src/config/families.py",
  "success_metrics=True, run_name_algo=True,", "success_metrics=False, run_name_algo=True,",
  "tests/test_config_families.py::test_the_facts_each_family_states"),
]


def table() -> str:
    """The bugs as docs/testing.md's table: number, bug and file, the test that must catch it."""
    rows = ["| # | planted bug | caught by |", "|---|---|---|"]
    rows += [f"| {i} | {name} (`{path}`) | `{test.split('::')[-1]}` |" for i, (name, path, _, _, test) in enumerate(BUGS)]
    return "\n".join(rows) + "\n"


def main(argv=None) -> int:
    argv = list(argv if argv is not None else sys.argv[1:])
    if argv == ["--table"]:
        print(table(), end="")
        return 0
    if any(not a.isdigit() for a in argv):
        print(f"planted_bugs: expected bug numbers 0-{len(BUGS) - 1} or --table, got {' '.join(argv)}", file=sys.stderr)
        return 2
    only = set(argv)
    missed = 0
    for i, (name, path, old, new, test) in enumerate(BUGS):
        if only and str(i) not in only:
            continue
        f = ROOT / path
        text = f.read_text()
        if text.count(old) != 1:
            print(f"{i:2d} {name}: the planted text is not in {path} (once)")
            missed += 1
            continue
        f.write_text(text.replace(old, new))
        try:
            # -m "": the named test runs even where it is marked slow (the default addopts deselect those)
            proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-m", "", "-p", "no:cacheprovider", test],
                                  cwd=ROOT, capture_output=True, text=True, timeout=900)
        finally:
            f.write_text(text)
        caught = proc.returncode == 1  # a failing test; 0 passed, other codes are errors
        missed += not caught
        print(f"{i:2d} {name}: {'caught' if caught else f'NOT CAUGHT (pytest exit {proc.returncode})'} by {test}",
              flush=True)
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
