"""Planted bugs: apply each one to the source, run the test meant to catch it, and revert.

`python -m tools.planted_bugs [INDEX ...]` prints one line per bug, "caught" when its test fails,
and exits 1 if any bug was not caught (docs/testing.md lists them). It edits files in place and
restores each one afterwards (also on Ctrl+C): run it on a clean checkout.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# (what the bug is, file, exact text, replacement, the test that must fail)
BUGS = [
 ("1 swapped ppo_loss arguments (log-prob <-> entropy)", "src/algos/ppo.py",
  'return ppo_loss(dist.log_prob(batch["action"]), dist.entropy(),', 'return ppo_loss(dist.entropy(), dist.log_prob(batch["action"]),',
  "tests/algos/test_ppo.py::test_ppo_training_step_equals_the_reference_loss_and_gradient"),
 ("1 wrong Adam eps", "src/algos/ppo.py", "lr=a.lr, eps=a.adam_eps)", "lr=a.lr, eps=1e-8)",
  "tests/algos/test_ppo.py::test_optimizer_settings_are_read_back_from_the_built_objects"),
 ("1 dropped AMSGrad (A2C)", "src/algos/a2c.py", "eps=a.adam_eps, amsgrad=a.amsgrad)", "eps=a.adam_eps)",
  "tests/algos/test_ppo.py::test_optimizer_settings_are_read_back_from_the_built_objects"),
 ("1 dropped gradient clip", "src/runtime/trainer.py", "else cfg.algo.max_grad_norm,", "else None,",
  "tests/algos/test_ppo.py::test_optimizer_settings_are_read_back_from_the_built_objects"),
 ("1 A2C value term with a mean over steps instead of SAVN's sum", "src/algos/losses.py",
  "    per_worker = lambda x: x.sum(0).mean()  # noqa: E731", "    per_worker = lambda x: x.mean()  # noqa: E731",
  "tests/algos/test_ppo.py::test_a2c_training_step_equals_savns_loss_written_out"),
 ("2 normalized reward fed as prev_reward", "src/rollout/datamodule.py",
  "                s.reward[t] = self.normalizer(reward, runner.carry.first) if self.normalizer else reward\n",
  "                s.reward[t] = self.normalizer(reward, runner.carry.first) if self.normalizer else reward\n                runner.carry.prev_reward = s.reward[t].clone()\n",
  "tests/rollout/test_datamodule.py::test_rl2_rollout_carries_previous_action_and_raw_reward_and_normalizes_the_reward"),
 ("2 reward normalization skipped inside the rollout", "src/rollout/datamodule.py",
  "s.reward[t] = self.normalizer(reward, runner.carry.first) if self.normalizer else reward", "s.reward[t] = reward",
  "tests/rollout/test_datamodule.py::test_rl2_rollout_carries_previous_action_and_raw_reward_and_normalizes_the_reward"),
 ("3 no reshuffle between epochs", "src/algos/ppo.py", "yield from torch.randperm(num_envs).chunk(", "yield from torch.arange(num_envs).chunk(",
  "tests/rollout/test_datamodule.py::test_the_iterable_collects_once_and_yields_every_env_once_per_epoch"),
 ("3 a rollout collected before every minibatch", "src/rollout/datamodule.py",
  "        for env_idx in dm.learner.minibatch_schedule(dm.storage.num_envs):\n",
  "        for env_idx in dm.learner.minibatch_schedule(dm.storage.num_envs):\n            dm.collect(dm.learner.agent)\n",
  "tests/rollout/test_datamodule.py::test_the_iterable_collects_once_and_yields_every_env_once_per_epoch"),
 ("4 the first N episodes instead of N per env", "src/rollout/evaluation.py",
  "                if done_count[ep[\"env\"]] < quota[ep[\"env\"]]:\n                    episodes.append(ep)",
  "                if len(episodes) < quota.sum():\n                    episodes.append(ep)",
  "tests/rollout/test_evaluation.py::test_every_env_contributes_the_same_number_of_episodes"),
 ("4 test split drawn from the training levels", "src/envs/procgen.py",
  "start = env.test_start_level if env.test_start_level is not None \\\n                else env.start_level + env.num_levels",
  "start = env.start_level",
  "tests/rollout/test_evaluation.py::test_procgen_test_levels_lie_outside_the_training_range"),
 ("5 KL measured against the new policy's own logits", "src/diagnostics/kl.py",
  'return kl_old_new(s.extras["logits"][:, idx].to(device), new_logits)', 'return kl_old_new(new_logits, new_logits)',
  "tests/diagnostics/test_kl_variance.py::test_kl_is_zero_before_any_update_and_exact_after_a_known_policy_change"),
 ("5 value error on the lambda-return", "src/diagnostics/variance.py", "s.next_first, pl_module.cfg.algo.gamma, 1.0)", "s.next_first, pl_module.cfg.algo.gamma, 0.95)",
  "tests/diagnostics/test_kl_variance.py::test_advantage_variance_and_value_error_recomputed_from_the_storage"),
 ("5 prediction error against Q instead of V", "src/diagnostics/true_values.py",
  'variance_decomposition(q_t, est["v"], est["v_hat"])', 'variance_decomposition(q_t, q_t, est["v_hat"])',
  "tests/diagnostics/test_true_values.py::test_measurement_matches_an_independent_recomputation"),
 ("5 benchmark counts the env step as inference", "tools/loop_benchmark.py",
  'self.updates.append({"wall": wall, "env": rollout.env_seconds,', 'self.updates.append({"wall": wall, "env": 0.0,',
  "tests/tools/test_benchmark.py::test_the_timer_puts_planted_delays_in_their_own_parts"),
 ("6 weights not loaded (strict=False into a fresh agent, keys renamed)", "src/runtime/checkpoints.py",
  "        agent.load_state_dict(weights)", "        agent.load_state_dict({}, strict=False)",
  "tests/runtime/test_checkpoints.py::test_good_checkpoint_loads_safely_with_rng_and_run"),
 ("6 a resume that starts from other weights than the checkpoint's", "src/algos/base.py",
  "    def on_load_checkpoint(self, checkpoint: dict) -> None:\n",
  "    def on_load_checkpoint(self, checkpoint: dict) -> None:\n        checkpoint['state_dict'] = {k: v * 0.5 for k, v in checkpoint['state_dict'].items()}\n",
  "tests/runtime/test_resume.py::test_resume_continues_the_same_run_without_gap_or_duplicate"),
 ("7 parameter check against the rank's own copy", "src/runtime/distributed.py",
  "    return torch.stack([(g - gathered[0]).abs().max() for g in gathered]).max()", "    return (flat - flat).abs().max()",
  "tests/runtime/test_distributed.py::test_distributed_helpers_on_two_real_ranks"),
 ("7 an empty rank counted with weight 1", "src/runtime/distributed.py",
  "                metric.update(torch.zeros(1, device=device), weight=0.0)", "                metric.update(torch.zeros(1, device=device), weight=1.0)",
  "tests/runtime/test_distributed.py::test_distributed_helpers_on_two_real_ranks"),
 ("7 no per-rank offset in reseed_per_rank", "src/runtime/distributed.py", "    torch.manual_seed(base + rank)", "    torch.manual_seed(base)",
  "tests/runtime/test_distributed.py::test_distributed_helpers_on_two_real_ranks"),
 ("8 progress bar off by default", "src/schema.py", "    progress_bar: bool = True", "    progress_bar: bool = False",
  "tests/test_train.py::test_default_settings_run_bar_periodic_checkpoints_and_tracking_uri_from_the_environment"),
 ("8 MLFLOW_TRACKING_URI ignored", "src/runtime/tracking.py", '    return os.environ.get("MLFLOW_TRACKING_URI") or DEFAULT_TRACKING_URI', "    return DEFAULT_TRACKING_URI",
  "tests/test_train.py::test_default_settings_run_bar_periodic_checkpoints_and_tracking_uri_from_the_environment"),
 ("8 periodic checkpoints never written", "src/runtime/trainer.py", 'filename="update{epoch:05d}", every_n_epochs=every,', 'filename="update{epoch:05d}", every_n_epochs=10**6,',
  "tests/test_train.py::test_default_settings_run_bar_periodic_checkpoints_and_tracking_uri_from_the_environment"),
 ("8 tool_run leaves a failed run RUNNING", "src/runtime/tracking.py", '        client.set_terminated(run_id, "FAILED")\n', "",
  "tests/runtime/test_tracking.py::test_tool_run_finishes_or_fails_with_its_block"),
 ("8 a signal before fit is ignored", "src/runtime/faults.py", "        self.guard.request_stop()\n        if trainer.received_sigterm:", "        if False:",
  "tests/runtime/test_faults.py::test_a_signal_before_fit_starts_stops_at_its_start_with_a_killed_run"),
 ("15 worker gradients not copied to the shared parameters", "src/algos/a3c.py",
  "            shared.grad = local.grad", "            shared.grad = None",
  "tests/algos/test_a3c.py::test_two_workers_update_one_shared_parameter_set_and_optimizer"),
 ("15 worker never syncs its local weights from the shared ones", "src/algos/a3c.py",
  "        self.agent.load_state_dict(self.shared.state_dict())  # sync with the shared weights", "        pass",
  "tests/algos/test_a3c.py::test_the_loss_replays_the_acting_steps_exactly"),
 ("15 the loss replay starts from a zero state instead of the rollout's", "src/algos/a3c.py",
  'batch["first"], batch.get("state"))\n        dist', 'batch["first"], None)\n        dist',
  "tests/algos/test_a3c.py::test_the_loss_replays_the_acting_steps_exactly"),
 ("15 LSTM input-weight gradient dropped", "src/models/stepwise_lstm.py",
  "        return g.t() @ x, None", "        return torch.zeros_like(g.t() @ x), None",
  "tests/models/test_stepwise_lstm.py::test_values_and_gradients_equal_lstmcell_across_an_episode_cut"),
 ("16 a first-order meta-gradient (inner steps without create_graph)", "src/models/savn.py",
  "sgd_step(self.params[b], self.names, loss, self.lr, create_graph=self.meta)",
  "sgd_step(self.params[b], self.names, loss, self.lr, create_graph=False)",
  "tests/models/test_savn_agent.py::test_the_meta_gradient_matches_finite_differences_through_one_inner_step"),
 ("16 the inner step adapts the learned loss's own parameters", "src/models/savn.py",
  "if not n.startswith(LEARNED)]", "if True]",
  "tests/models/test_savn_agent.py::test_one_inner_step_is_the_hand_computed_sgd_step_and_leaves_the_learned_loss_alone"),
 ("16 the learned loss pads on the right (not causal)", "src/models/savn.py",
  "F.pad(x, ((self.kernel_size - 1) * conv.dilation[0], 0))", "F.pad(x, (0, (self.kernel_size - 1) * conv.dilation[0]))",
  "tests/models/test_savn_agent.py::test_one_inner_step_is_the_hand_computed_sgd_step_and_leaves_the_learned_loss_alone"),
 ("16 the learned loss's rows carry the reward", "src/models/savn.py",
  "self.rows[b].append(torch.cat([h[i], p[i]]))", "self.rows[b].append(torch.cat([h[i], p[i] + prev_reward[0, b]]))",
  "tests/models/test_savn_agent.py::test_the_learned_loss_takes_no_reward_input"),
 ("16 evaluation cuts an adapting env's recurrence at every step", "src/models/savn.py",
  "        if self.own[b] is None or self.cut[b]:", "        if True:",
  "tests/models/test_savn_agent.py::test_one_inner_step_is_the_hand_computed_sgd_step_and_leaves_the_learned_loss_alone"),
 ("16 evaluation batches the adapting envs (their graphs tied together)", "src/models/savn.py",
  "            runs = [([b], True, self._own_state(b, state)) for b in range(B) if self.adapts(b)]",
  "            runs = [([b for b in range(B) if self.adapts(b)], True, state)] if any(map(self.adapts, range(B))) else []",
  "tests/models/test_savn_agent.py::test_a_batch_of_envs_adapts_each_env_as_if_it_ran_alone"),
 ("16 the SAVN worker acts without the meta graph", "src/algos/savn.py",
  "policy = self.agent.episode_policy(meta=True)", "policy = self.agent.episode_policy(meta=False)",
  "tests/algos/test_savn.py::test_a_rollout_is_one_episode_whose_meta_update_trains_the_learned_loss"),
 ("16 the KL diagnostic compares with the unadapted agent", "src/diagnostics/kl.py",
  'if hasattr(agent, "episode_policy"):', "if False:",
  "tests/algos/test_savn.py::test_the_kl_diagnostic_replays_the_adapted_acting_policy"),
 ("26 SPL over the shortest path in actions (L / P, not SAVN's states L + 1)", "src/envs/nav_metrics.py",
  "best = torch.as_tensor(shortest_path, dtype=torch.float64) + 1", "best = torch.as_tensor(shortest_path, dtype=torch.float64)",
  "tests/envs/test_nav_metrics.py::test_an_optimal_agent_scores_one_and_two_extra_moves_score_l_plus_1_over_l_plus_3"),
 ("26 the L >= 5 bucket needs 5 actions (SAVN: 5 states)", "src/envs/nav_metrics.py",
  "return shortest_path + 1 >= min_states", "return shortest_path >= min_states",
  "tests/envs/test_nav_metrics.py::test_the_long_bucket_starts_at_a_shortest_path_of_four_actions"),
 ("26 the A3C replay draws new dropout masks", "src/algos/a3c.py",
  "batch.get(\"state\"),\n                         **replay_inputs(batch))", "batch.get(\"state\"))",
  "tests/algos/test_a3c.py::test_the_loss_replays_the_acting_steps_exactly"),
 ("26 every eval env plays the fixed list from its start", "src/envs/navigation.py",
  "mine[i::self.num_envs] if len(mine[i::self.num_envs])", "mine[0::self.num_envs] if len(mine[i::self.num_envs])",
  "tests/envs/test_nav_episodes.py::test_each_env_plays_its_share_of_the_list_in_order"),
 ("26 model selection takes the last checkpoint", "src/evaluate.py",
  'best = max(candidates, key=lambda c: (c["val"]["eval/val/success"], c["val"]["eval/val/spl"], c["env_steps"]))',
  'best = candidates[-1]',
  "tests/test_evaluate.py::test_best_of_picks_the_best_val_checkpoint_and_reports_it_on_test"),
 ("26 parameters without a gradient hand Adam None (SAVN: zeros)", "src/algos/a3c.py",
  "shared.grad = local.grad if local.grad is not None else torch.zeros_like(shared)", "shared.grad = local.grad",
  "tests/algos/test_savn.py::test_a_rollout_is_one_episode_whose_meta_update_trains_the_learned_loss"),
 ("26 SAVN's meta-gradient clipped at A3C's 100", "src/algos/a3c.py",
  "torch.nn.utils.clip_grad_norm_(self.agent.parameters(), self.cfg.algo.max_grad_norm)",
  "torch.nn.utils.clip_grad_norm_(self.agent.parameters(), 100.0)",
  "tests/algos/test_savn.py::test_the_meta_gradient_is_not_clipped_and_a3cs_gradient_is"),
 ("26 training starts at either horizon (SAVN: 0)", "src/envs/navigation.py",
  "level = np.array([ns.parse_state(key)[3] == 0 for key in sc.states])", "level = np.ones(len(sc.states), dtype=bool)",
  "tests/envs/test_navigation.py::test_shortest_paths_are_bfs_distances_to_seeing_states"),
 ("26 targets drawn uniformly over classes (SAVN: by instance)", "src/envs/navigation.py",
  "if ns.object_class(oid) == c and len(where))", "if ns.object_class(oid) == c and len(where)) * 0 + [k]",
  "tests/envs/test_navigation.py::test_targets_are_drawn_by_instance_and_room_types_in_turn"),
 ("28 A3C: returns and advantages swapped", "src/algos/a3c.py",
  "            s.advantages.copy_(advantages)\n            s.returns.copy_(returns)",
  "            s.advantages.copy_(returns)\n            s.returns.copy_(advantages)", "tests/algos/test_a3c.py::test_a_worker_update_equals_a_hand_computation"),
 ("28 A3C: the value and entropy coefficients swapped", "src/algos/a3c.py",
  "batch[\"advantages\"], batch[\"returns\"], a.ent_coef, a.vf_coef)",
  "batch[\"advantages\"], batch[\"returns\"], a.vf_coef, a.ent_coef)", "tests/algos/test_a3c.py::test_a_worker_update_equals_a_hand_computation"),
 ("28 A3C: next_value = 0 on a segment cut mid-episode", "src/algos/a3c.py",
  "next_value = torch.zeros(1) if bool(next_first.all()) else runner.bootstrap().value",
  "next_value = torch.zeros(1)", "tests/algos/test_a3c.py::test_a_worker_update_equals_a_hand_computation"),
 ("28 A3C: no gradient clip", "src/algos/a3c.py",
  "torch.nn.utils.clip_grad_norm_(self.agent.parameters(), self.cfg.algo.max_grad_norm)",
  "torch.nn.utils.clip_grad_norm_(self.agent.parameters(), float(\"inf\"))", "tests/algos/test_a3c.py::test_a_worker_update_equals_a_hand_computation"),
 ("28 SharedAdam without AMSGrad", "src/algos/shared_adam.py",
  "super().__init__(params, lr=lr, eps=eps, amsgrad=amsgrad, betas=betas, fused=True)",
  "super().__init__(params, lr=lr, eps=eps, amsgrad=False, betas=betas, fused=True)", "tests/algos/test_a3c.py::test_a_worker_update_equals_a_hand_computation"),
 ("28 SAVN: a new episode in the same env keeps the adapted weights", "src/models/savn.py",
  "self.params[b], self.rows[b], self.inner[b], self.cut[b], self.own[b] = self.theta0, [], 0, True, None",
  "self.params[b], self.rows[b], self.inner[b], self.cut[b], self.own[b] = self.params[b], [], 0, True, None",
  "tests/models/test_savn_agent.py::test_two_episodes_adapt_once_each_and_the_second_starts_from_theta0"),
 ("28 SAVN: an env past gradient_limit acts with theta_0", "src/models/savn.py",
  "out = self._forward(self.params[idx[0]], idx,", "out = self._forward(self.params[idx[0]] if grad else self.theta0, idx,",
  "tests/models/test_savn_agent.py::test_two_episodes_adapt_once_each_and_the_second_starts_from_theta0"),
 ("28 SAVN: the meta-loss's value term detached", "src/algos/savn.py",
  "terms = a2c_loss(stack(logprob), stack(entropy), stack(value),",
  "terms = a2c_loss(stack(logprob), stack(entropy), stack(value).detach(),", "tests/algos/test_savn.py::test_the_meta_gradient_equals_an_independent_replay_of_the_episode"),
 ("28 SAVN: the worker's inner steps first-order", "src/models/savn.py",
  "return AdaptingPolicy(self, self.adapt_every, self.gradient_limit, self.inner_lr, meta)",
  "return AdaptingPolicy(self, self.adapt_every, self.gradient_limit, self.inner_lr, False)", "tests/algos/test_savn.py::test_the_meta_gradient_equals_an_independent_replay_of_the_episode"),
 ("28 SharedAdam with torch's default eps", "src/algos/shared_adam.py",
  "super().__init__(params, lr=lr, eps=eps, amsgrad=amsgrad, betas=betas, fused=True)",
  "super().__init__(params, lr=lr, eps=1e-8, amsgrad=amsgrad, betas=betas, fused=True)", "tests/algos/test_a3c.py::test_a_worker_update_equals_a_hand_computation"),
]


def main(argv=None) -> int:
    only = set(argv if argv is not None else sys.argv[1:])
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
            proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", test],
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
