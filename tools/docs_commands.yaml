# Every command of the README and the docs (tools/docs_commands.py's rule) and how it is checked:
# run | tiny: COMMAND | test: FILE::NAME | hours: REASON.  python -m tools.docs_commands --list
README.md:
- cmd: python3.11 -m venv .venv && .venv/bin/pip install -e . && .venv/bin/python -m src.train --config coinrun_dynamic.yaml
  check: 'tiny: python3.11 -m venv --without-pip "$TMPDIR/venv" && .venv/bin/pip install --dry-run --no-deps --no-build-isolation -q -e . && .venv/bin/python -m src.train --config coinrun_dynamic.yaml trainer.total_steps=64 env.num_envs=2 algo.num_steps=16 algo.num_minibatches=2 algo.update_epochs=1 eval.num_episodes=1 eval.num_envs=1 eval.video_episodes=0 diagnostics.frame_figures=false trainer.torch_threads=1 trainer.progress_bar=false'
- cmd: python3.11 -m venv .venv && .venv/bin/pip install -q -e ".[test]" && .venv/bin/python -m pytest
  check: 'hours: the whole default suite (about 17 min on 2 cores, beside the venv and install); .ci/run runs exactly this line on every CI run'
- cmd: python3.11 -m venv .venv && .venv/bin/pip install -e .
  check: 'tiny: python3.11 -m venv --without-pip "$TMPDIR/venv" && .venv/bin/pip install --dry-run --no-deps --no-build-isolation -q -e .'
- cmd: .venv/bin/python -m src.train --config coinrun_dynamic.yaml trainer.total_steps=4096 env.num_envs=8 algo.num_steps=256
  check: 'tiny: .venv/bin/python -m src.train --config coinrun_dynamic.yaml trainer.total_steps=64 env.num_envs=2 algo.num_steps=16 algo.num_minibatches=2 algo.update_epochs=1 eval.num_episodes=1 eval.num_envs=1 eval.video_episodes=0 diagnostics.frame_figures=false trainer.torch_threads=1 trainer.progress_bar=false'
- cmd: .venv/bin/python -m src.train --config coinrun_dynamic.yaml trainer.total_steps=4096 env.num_envs=8 algo.num_steps=256 --dry-run
  check: run
- cmd: .venv/bin/mlflow ui --backend-store-uri sqlite:///mlruns/mlflow.db
  check: 'tiny: setsid .venv/bin/mlflow ui --backend-store-uri sqlite:///mlruns/mlflow.db --port 5987 > ui.log 2>&1 & ui=$!; ok=1; for s in $(seq 120); do if .venv/bin/python -c "import urllib.request as u; u.urlopen(''http://127.0.0.1:5987/'')" 2>/dev/null; then ok=0; break; fi; sleep 1; done; kill -- -$ui; exit $ok'
- cmd: .venv/bin/python -m tools.mlflow_view
  check: 'tiny: .venv/bin/python -m src.train --config multiscene_dynamic.yaml trainer.total_steps=64 env.num_envs=2 algo.num_steps=16 algo.num_minibatches=2 algo.update_epochs=1 eval.num_episodes=1 eval.num_envs=1 eval.video_episodes=0 diagnostics.frame_figures=false trainer.torch_threads=1 trainer.progress_bar=false diagnostics.true_values_states=4 diagnostics.true_values_final_states=4 diagnostics.true_values_rollouts=2 && .venv/bin/python -m tools.mlflow_view'
docs/analysis.md:
- cmd: .venv/bin/python -m tools.compare_runs --experiment coinrun [--tag key=value] [--out DIR]
  check: 'test: tests/tools/test_compare_runs.py::test_outputs_numbers_and_logged_run'
- cmd: .venv/bin/python -m tools.estimate_true_values --checkpoint PATH --levels 50 --states 1000
  check: 'test: tests/tools/test_estimate_true_values.py::test_multiscene_matrix_against_monte_carlo_truth'
- cmd: .venv/bin/python -m tools.estimate_true_values --checkpoint PATH --levels 50 --states 1000 --method both --rollouts 4
  check: 'test: tests/tools/test_estimate_true_values.py::test_procgen_bossfight_both_methods'
- cmd: .venv/bin/python -m tools.cluster_values --values outputs/true_values/RUN_both.npz [--key rollout_values] [--write-config coinrun_nb [--base coinrun_dynamic.yaml] [--force]]
  check: 'test: tests/tools/test_cluster_values.py::test_write_config_sets_num_basis_and_refuses_to_overwrite'
- cmd: .venv/bin/python -m tools.variance_saturation --config coinrun_baseline.yaml --levels 10,50,100,500,1000 --steps 5000000 --seeds 3 --jobs 2 [key=value overrides for every cell]
  check: 'test: tests/tools/test_variance_saturation.py::test_a_failed_child_is_reported_and_the_others_finish'
- cmd: .venv/bin/python -m tools.variance_saturation $SWEEP --init
  check: 'test: tests/tools/test_variance_saturation.py::test_slurm_style_cells_then_collect'
- cmd: jid=$(sbatch --parsable --array=0-14 --cpus-per-task=8 --time=2-00:00:00 --wrap ".venv/bin/python -m tools.variance_saturation $SWEEP --cell \$SLURM_ARRAY_TASK_ID")
  check: 'test: tests/tools/test_variance_saturation.py::test_slurm_style_cells_then_collect'
- cmd: sbatch --dependency=afterany:$jid --wrap ".venv/bin/python -m tools.variance_saturation $SWEEP --collect"
  check: 'test: tests/tools/test_variance_saturation.py::test_slurm_style_cells_then_collect'
docs/multiscene/functional_plan.md:
- cmd: .venv/bin/python -m tools.regime_map --settings default,delayed_cue,shared_goal --critics baseline,dynamic,oracle_after_cue --seeds 1 --first-seed S --steps 327680 --families measure --p-key p_signflip --log-ratio pred_error_auc,pred_error_final --name functional_sS --jobs 2 --docs docs/multiscene/functional/seed_S trainer.checkpoint_every_n_updates=40 trainer.torch_threads=1
  check: 'test: tests/tools/test_regime_map.py::test_seed_blocks_with_the_oracle_arm_merge_into_one_pre_registered_test'
- cmd: .venv/bin/python -m tools.regime_map --settings default,delayed_cue,shared_goal --critics baseline,dynamic,oracle_after_cue --seeds 10 --steps 327680 --families measure --p-key p_signflip --log-ratio pred_error_auc,pred_error_final --name functional --docs docs/multiscene/functional --previous docs/multiscene/functional/seed_0/regime_map.json ... (one per block) trainer.checkpoint_every_n_updates=40 trainer.torch_threads=1
  check: 'test: tests/tools/test_regime_map.py::test_seed_blocks_with_the_oracle_arm_merge_into_one_pre_registered_test'
docs/multiscene/replication_no_cue_plan.md:
- cmd: .venv/bin/python -m tools.regime_map --settings no_cue --seeds 30 --first-seed 100 --name replication_no_cue --jobs 2 --docs docs/multiscene/replication_no_cue trainer.torch_threads=1
  check: 'test: tests/tools/test_regime_map.py::test_a_tiny_real_regime_map_writes_its_table_figure_and_parent_artifacts'
- cmd: .venv/bin/python -m tools.replication --hypothesis no_cue:pred_error_final --new no_cue=docs/multiscene/replication_no_cue/regime_map.json --out docs/multiscene/replication_no_cue
  check: 'test: tests/tools/test_replication.py::test_a_later_plans_hypothesis_with_its_log_ratio_and_a_bad_one_refused'
docs/multiscene/replication_plan.md:
- cmd: .venv/bin/python -m tools.regime_map --settings small_net --seeds 20 --first-seed 100 --name replication_small_net --jobs 1 trainer.torch_threads=1
  check: 'test: tests/tools/test_regime_map.py::test_a_tiny_real_regime_map_writes_its_table_figure_and_parent_artifacts'
- cmd: .venv/bin/python -m tools.regime_map --settings delayed_cue --seeds 30 --first-seed 100 --name replication_delayed_cue --jobs 1 trainer.torch_threads=1
  check: 'test: tests/tools/test_regime_map.py::test_a_tiny_real_regime_map_writes_its_table_figure_and_parent_artifacts'
docs/multiscene.md:
- cmd: .venv/bin/python -m tools.regime_map --settings no_cue --seeds 30 --first-seed 100 --name replication_no_cue --jobs 2 --docs docs/multiscene/replication_no_cue trainer.torch_threads=1
  check: 'test: tests/tools/test_regime_map.py::test_a_tiny_real_regime_map_writes_its_table_figure_and_parent_artifacts'
- cmd: .venv/bin/python -m tools.replication --hypothesis no_cue:pred_error_final --new no_cue=docs/multiscene/replication_no_cue/regime_map.json --out docs/multiscene/replication_no_cue
  check: 'test: tests/tools/test_replication.py::test_a_later_plans_hypothesis_with_its_log_ratio_and_a_bad_one_refused'
- cmd: .venv/bin/python -m tools.regime_map --list
  check: run
- cmd: .venv/bin/python -m tools.regime_map --jobs 2 --docs docs/regime_map trainer.torch_threads=1
  check: 'tiny: .venv/bin/python -m tools.regime_map --settings default --seeds 1 --steps 128 --jobs 2 --docs docs/regime_map env.num_envs=2 algo.num_steps=16 algo.num_minibatches=2 algo.update_epochs=1 eval.num_episodes=1 eval.num_envs=1 eval.video_episodes=0 diagnostics.frame_figures=false trainer.torch_threads=1 trainer.progress_bar=false diagnostics.true_values_states=4 diagnostics.true_values_final_states=4 diagnostics.true_values_rollouts=2 && .venv/bin/python -m tools.regime_mechanism --grid default --seeds 1 --steps 128 --alpha-episodes 4 --reps 50 --docs docs/regime_map env.num_envs=2 algo.num_steps=16 algo.num_minibatches=2 algo.update_epochs=1 eval.num_episodes=1 eval.num_envs=1 eval.video_episodes=0 diagnostics.frame_figures=false trainer.torch_threads=1 trainer.progress_bar=false diagnostics.true_values_states=4 diagnostics.true_values_final_states=4 diagnostics.true_values_rollouts=2'
- cmd: .venv/bin/python -m tools.regime_mechanism --docs docs/regime_map trainer.torch_threads=1
  check: 'tiny: .venv/bin/python -m tools.regime_map --settings default --seeds 1 --steps 128 --jobs 2 --docs docs/regime_map env.num_envs=2 algo.num_steps=16 algo.num_minibatches=2 algo.update_epochs=1 eval.num_episodes=1 eval.num_envs=1 eval.video_episodes=0 diagnostics.frame_figures=false trainer.torch_threads=1 trainer.progress_bar=false diagnostics.true_values_states=4 diagnostics.true_values_final_states=4 diagnostics.true_values_rollouts=2 && .venv/bin/python -m tools.regime_mechanism --grid default --seeds 1 --steps 128 --alpha-episodes 4 --reps 50 --docs docs/regime_map env.num_envs=2 algo.num_steps=16 algo.num_minibatches=2 algo.update_epochs=1 eval.num_episodes=1 eval.num_envs=1 eval.video_episodes=0 diagnostics.frame_figures=false trainer.torch_threads=1 trainer.progress_bar=false diagnostics.true_values_states=4 diagnostics.true_values_final_states=4 diagnostics.true_values_rollouts=2'
- cmd: .venv/bin/python -m tools.regime_map --render docs/regime_map/regime_map.json
  check: run
- cmd: .venv/bin/python -m tools.trained_alpha outputs/multiscene/<run id>/checkpoints
  check: 'test: tests/tools/test_trained_alpha_tool.py::test_every_checkpoint_of_a_run_folder_in_step_order'
- cmd: .venv/bin/python -m tools.regime_mechanism --settings small_net --grid small_net --seeds 20 --first-seed 100 trainer.torch_threads=1
  check: 'test: tests/tools/test_regime_mechanism.py::test_the_tool_reads_a_regime_map_sweep_and_writes_curves_and_clusters'
- cmd: .venv/bin/python -m tools.regime_map --init --tracking-uri $URI trainer.torch_threads=1
  check: 'test: tests/tools/test_regime_map.py::test_by_default_the_map_writes_under_outputs_and_nothing_under_docs'
- cmd: for i in $(.venv/bin/python -c "from tools import regime_map as rm; a = rm.parse_args(['trainer.torch_threads=1']); print(*[i for i, (g, c, s) in enumerate(a.cells) if c == 'dynamic'])"); do
  check: 'test: tests/tools/test_variance_saturation.py::test_slurm_style_cells_then_collect'
- cmd: .venv/bin/python -m tools.regime_map --cell $i --tracking-uri $URI trainer.torch_threads=1
  check: 'test: tests/tools/test_variance_saturation.py::test_slurm_style_cells_then_collect'
- cmd: .venv/bin/python -m tools.regime_mechanism --tracking-uri $URI --out outputs/grid_alpha --same-as docs/regime_map/regime_map.json --docs docs/regime_map/trained_alpha trainer.torch_threads=1
  check: 'test: tests/tools/test_regime_mechanism.py::test_the_tool_reads_a_regime_map_sweep_and_writes_curves_and_clusters'
- cmd: .venv/bin/python -m tools.head_check outputs/multiscene/<run id>/checkpoints/last.ckpt [...]
  check: 'test: tests/tools/test_head_check_tool.py::test_the_check_on_a_real_checkpoint'
- cmd: .venv/bin/python -m tools.ablation --list
  check: run
- cmd: .venv/bin/python -m tools.ablation --jobs 2
  check: 'test: tests/tools/test_ablation.py::test_collect_compares_each_variant_with_the_default_paired_by_seed'
- cmd: .venv/bin/python -m tools.sweep --configs multiscene_dynamic.yaml --seeds 5 --steps 327680 --experiment multiscene --name budget_8x trainer.checkpoint_every_n_updates=40
  check: 'test: tests/test_sweep.py::test_signal_stops_the_sweep_and_the_rerun_resumes_the_killed_cell'
- cmd: .venv/bin/python -m tools.trained_alpha outputs/multiscene/<run id>/checkpoints ... --out docs/multiscene/budget/trained_alpha.json --curve docs/multiscene/budget/curve.md
  check: 'test: tests/tools/test_trained_alpha_tool.py::test_every_checkpoint_of_a_run_folder_in_step_order'
- cmd: .venv/bin/python -m tools.regime_map --settings small_net --seeds 20 --first-seed 100 --name replication_small_net --jobs 2 trainer.torch_threads=1
  check: 'test: tests/tools/test_regime_map.py::test_a_tiny_real_regime_map_writes_its_table_figure_and_parent_artifacts'
- cmd: .venv/bin/python -m tools.regime_map --settings delayed_cue --seeds 30 --first-seed 100 --name replication_delayed_cue --jobs 2 trainer.torch_threads=1
  check: 'test: tests/tools/test_regime_map.py::test_a_tiny_real_regime_map_writes_its_table_figure_and_parent_artifacts'
- cmd: .venv/bin/python -m tools.replication --new small_net=outputs/regime_map/<key>/regime_map.json --new delayed_cue=outputs/regime_map/<key>/regime_map.json
  check: 'tiny: .venv/bin/python -m tools.replication --new small_net=docs/multiscene/replication/small_net_regime_map.json --new delayed_cue=docs/multiscene/replication/delayed_cue_regime_map.json'
- cmd: .venv/bin/python -m src.train --config multiscene_dynamic.yaml
  check: 'tiny: .venv/bin/python -m src.train --config multiscene_dynamic.yaml trainer.total_steps=64 env.num_envs=2 algo.num_steps=16 algo.num_minibatches=2 algo.update_epochs=1 eval.num_episodes=1 eval.num_envs=1 eval.video_episodes=0 diagnostics.frame_figures=false trainer.torch_threads=1 trainer.progress_bar=false diagnostics.true_values_states=4 diagnostics.true_values_final_states=4 diagnostics.true_values_rollouts=2'
- cmd: .venv/bin/python -m tools.multiscene_table --seeds 5
  check: 'test: tests/tools/test_multiscene_table.py::test_quick_table_writes_everything'
- cmd: .venv/bin/python -m src.train --config multiscene_dynamic.yaml env.multiscene.cue=none env.multiscene.reward_noise=0.1 env.multiscene.goal_layout=shared
  check: 'test: tests/test_train.py::test_tiny_run_is_tracked_in_mlflow'
docs/navigation.md:
- cmd: .venv/bin/python -m src.train --config navigation_dynamic_a3c.yaml
  check: 'test: tests/test_navigation_train.py::test_three_navigation_configs_build_the_three_critics'
- cmd: .venv/bin/python -m src.train --config navigation_dynamic_savn.yaml
  check: 'test: tests/algos/test_savn.py::test_a_savn_run_finishes_with_its_inner_step_metrics_evaluation_and_diagnostics'
- cmd: .venv/bin/python -m src.evaluate --best-of outputs/navigation/<run id>/checkpoints
  check: 'test: tests/test_evaluate.py::test_best_of_picks_the_best_val_checkpoint_and_reports_it_on_test'
- cmd: .venv/bin/python -m src.evaluate --untrained navigation_dynamic_a3c.yaml
  check: 'test: tests/test_evaluate.py::test_bad_checkpoints_exit_2_with_one_line'
- cmd: .venv/bin/python -m tools.sweep --configs navigation_a3c,navigation_dynamic_a3c,navigation_control_a3c,navigation_savn,navigation_dynamic_savn,navigation_control_savn --seeds 1 --steps 12000 --experiment table2_12k eval.every_n_updates=0 trainer.checkpoint_every_n_updates=5
  check: 'test: tests/test_sweep.py::test_signal_stops_the_sweep_and_the_rerun_resumes_the_killed_cell'
- cmd: .venv/bin/python -m tools.paper_table --sweep PARENT_RUN_ID --select-best
  check: 'test: tests/tools/test_paper_table.py::test_select_best_runs_on_the_navigation_runs_without_best_metrics'
- cmd: .venv/bin/python -m src.train --config navigation_small.yaml trainer.total_steps=20000 trainer.checkpoint_every_n_updates=2
  check: 'tiny: .venv/bin/python -m src.train --config navigation_small.yaml trainer.total_steps=40 trainer.checkpoint_every_n_updates=2 algo.num_workers=1 eval.num_episodes=1 eval.final_num_episodes=2 eval.num_envs=1 eval.video_episodes=0 diagnostics.frame_figures=false trainer.torch_threads=1 trainer.progress_bar=false'
- cmd: .venv/bin/python -m src.train --config navigation_small.yaml algo.name=savn algo.num_steps=30 algo.max_grad_norm=.inf trainer.total_steps=20000 trainer.checkpoint_every_n_updates=2
  check: 'test: tests/algos/test_savn.py::test_a_savn_run_finishes_with_its_inner_step_metrics_evaluation_and_diagnostics'
- cmd: .venv/bin/python -m src.evaluate --best-of outputs/navigation_small/<run id>/checkpoints
  check: 'test: tests/test_evaluate.py::test_best_of_picks_the_best_val_checkpoint_and_reports_it_on_test'
docs/procgen.md:
- cmd: .venv/bin/python -m tools.benchmarks.learning_check setup
  check: 'hours: installs cleanrl 1.2.0, gym 0.23.1, tensorboard, torch and Procgen from the package index into a venv of its own (minutes, about 2 GB); the learning check of docs/procgen.md ran on the venv it made'
- cmd: .venv/bin/python -m tools.benchmarks.learning_check cleanrl --seed 0 --steps 500000 --threads 1
  check: 'hours: 500,000 env steps of cleanrl took 2.4-2.5 h (2 seeds) on a 2-core AMD EPYC at one thread with another run beside each, in the venv that setup makes; its options and one-line errors: tests/tools/test_learning_check.py'
- cmd: .venv/bin/python -m src.train --config starpilot_cleanrl.yaml seed=0 trainer.torch_threads=1
  check: 'tiny: .venv/bin/python -m src.train --config starpilot_cleanrl.yaml seed=0 env.num_envs=2 algo.num_steps=16 algo.num_minibatches=2 algo.update_epochs=1 trainer.total_steps=64 eval.num_episodes=1 eval.num_envs=1 eval.video_episodes=0 diagnostics.frame_figures=false trainer.torch_threads=1 trainer.progress_bar=false'
- cmd: .venv/bin/python -m src.train --config starpilot_cleanrl.yaml model.recurrent=true model.critic=baseline trainer.torch_threads=1
  check: 'tiny: .venv/bin/python -m src.train --config starpilot_cleanrl.yaml model.recurrent=true model.critic=baseline env.num_envs=2 algo.num_steps=16 algo.num_minibatches=2 algo.update_epochs=1 trainer.total_steps=64 eval.num_episodes=1 eval.num_envs=1 eval.video_episodes=0 diagnostics.frame_figures=false trainer.torch_threads=1 trainer.progress_bar=false'
- cmd: .venv/bin/python -m src.train --config starpilot_cleanrl.yaml model.recurrent=true model.critic=dynamic trainer.torch_threads=1
  check: 'tiny: .venv/bin/python -m src.train --config starpilot_cleanrl.yaml model.recurrent=true model.critic=dynamic env.num_envs=2 algo.num_steps=16 algo.num_minibatches=2 algo.update_epochs=1 trainer.total_steps=64 eval.num_episodes=1 eval.num_envs=1 eval.video_episodes=0 diagnostics.frame_figures=false trainer.torch_threads=1 trainer.progress_bar=false'
- cmd: .venv/bin/python -m src.evaluate --untrained starpilot_cleanrl.yaml
  check: 'tiny: .venv/bin/python -m src.evaluate --untrained starpilot_cleanrl.yaml --episodes 2 --num-envs 2'
- cmd: .venv/bin/python -m tools.benchmarks.learning_check figure --untrained outputs/learning_check/untrained.json
  check: 'test: tests/tools/test_learning_check.py::test_the_figure_and_table_read_the_reference_csv_and_the_projects_mlflow_runs'
- cmd: .venv/bin/python -m tools.benchmarks.learning_check figure --record docs/procgen/learning_check.json --out outputs/learning_check_redrawn
  check: run
- cmd: .venv/bin/python -m tools.benchmarks.learning_check figure --merge docs/procgen/learning_check.json
  check: 'test: tests/tools/test_learning_check.py::test_merge_puts_a_stored_run_in_place_of_the_records_line_of_its_label_and_adds_the_rest'
- cmd: .venv/bin/python -m src.train --config caveflyer_control.yaml seed=3
  check: 'test: tests/test_train.py::test_tiny_run_is_tracked_in_mlflow'
- cmd: .venv/bin/python -m src.train --config configs/fruitbot_dynamic.yaml model.num_basis=4 env.num_levels=200
  check: 'test: tests/test_train.py::test_tiny_run_is_tracked_in_mlflow'
docs/reliability.md:
- cmd: .venv/bin/python -m src.train --resume outputs/coinrun/<run_id>/checkpoints/last.ckpt
  check: 'test: tests/run/test_resume.py::test_resume_continues_the_same_run_without_gap_or_duplicate'
- cmd: .venv/bin/python -m src.train --resume outputs/coinrun/<run_id>/checkpoints/last.ckpt trainer.total_steps=100000000
  check: 'test: tests/run/test_resume.py::test_resume_continues_the_same_run_without_gap_or_duplicate'
- cmd: .venv/bin/python -m src.train --resume last --config coinrun_dynamic.yaml
  check: 'tiny: .venv/bin/python -m src.train --config coinrun_dynamic.yaml trainer.total_steps=64 env.num_envs=2 algo.num_steps=16 algo.num_minibatches=2 algo.update_epochs=1 eval.num_episodes=1 eval.num_envs=1 eval.video_episodes=0 diagnostics.frame_figures=false trainer.torch_threads=1 trainer.progress_bar=false trainer.total_steps=32 && .venv/bin/python -m src.train --resume last --config coinrun_dynamic.yaml trainer.total_steps=64'
docs/running.md:
- cmd: .venv/bin/mlflow ui --backend-store-uri sqlite:///mlruns/mlflow.db
  check: 'tiny: setsid .venv/bin/mlflow ui --backend-store-uri sqlite:///mlruns/mlflow.db --port 5987 > ui.log 2>&1 & ui=$!; ok=1; for s in $(seq 120); do if .venv/bin/python -c "import urllib.request as u; u.urlopen(''http://127.0.0.1:5987/'')" 2>/dev/null; then ok=0; break; fi; sleep 1; done; kill -- -$ui; exit $ok'
- cmd: .venv/bin/python -m src.evaluate --run-id <run_id> --episodes 100
  check: 'test: tests/test_evaluate.py::test_run_id_finds_the_runs_last_checkpoint_through_mlflow'
- cmd: .venv/bin/python -m src.evaluate --run-id <run_id> --checkpoint best
  check: 'test: tests/test_evaluate.py::test_run_id_best_takes_the_checkpoint_best_of_chose'
- cmd: .venv/bin/python -m src.evaluate --run-id <run_id> --video 2
  check: 'test: tests/test_evaluate.py::test_run_id_with_video_records_gifs_into_the_run'
- cmd: .venv/bin/python -m src.evaluate --checkpoint outputs/coinrun/<run_id>/checkpoints/last.ckpt --episodes 100
  check: 'test: tests/test_evaluate.py::test_evaluation_is_logged_to_the_checkpoints_run'
docs/speed.md:
- cmd: .venv/bin/python -m tools.benchmarks.learning_check setup
  check: 'hours: installs cleanrl 1.2.0, gym 0.23.1, tensorboard, torch and Procgen from the package index into a venv of its own (minutes, about 2 GB); the AVX2 table of docs/speed.md ran on the venv it made'
- cmd: .venv/bin/python -m tools.benchmarks.cpu_kinds --out docs/speed
  check: 'hours: cleanrl twice and 10 loop benchmarks at the paper''s shape, hours where bf16 is emulated; the table, bad arguments and a tiny real run: tests/tools/test_cpu_kinds.py'
- cmd: .venv/bin/python -m tools.benchmarks.cpu_kinds --out docs/speed --modes eager_fp32,compiled_fp32
  check: 'hours: 41 min on a 2-core Zen 3 EPYC (docs/speed/cpu_avx2.json is its record); the tool is tested by tests/tools/test_cpu_kinds.py'
- cmd: .venv/bin/python -m tools.precision_check --seeds 10 --jobs 2 trainer.torch_threads=1
  check: 'hours: 20 multi-scene runs, 1.9 h on 2 cores; the tool is tested by tests/tools/test_precision_check.py'
- cmd: .venv/bin/python -m tools.benchmark --config coinrun_baseline.yaml model.recurrent=false trainer.precision=bf16-mixed
  check: 'tiny: .venv/bin/python -m tools.benchmark --config coinrun_baseline.yaml --variants baseline --updates 2 model.recurrent=false env.num_envs=2 algo.num_steps=16 algo.num_minibatches=2 algo.update_epochs=1 trainer.torch_threads=1'
- cmd: .venv/bin/python -m tools.benchmark --config coinrun_baseline.yaml trainer.precision=32-true --variants baseline
  check: 'test: tests/tools/test_benchmark.py'
- cmd: .venv/bin/python -m tools.gpu_check
  check: 'test: tests/tools/test_gpu_check.py::test_asking_for_cuda_without_one_is_one_line'
- cmd: .venv/bin/python -m tools.gpu_check --device cpu
  check: 'test: tests/tools/test_gpu_check.py::test_the_dry_check_on_the_cpu_passes'
- cmd: .venv/bin/python -m src.train --config coinrun_dynamic.yaml trainer.accelerator=gpu trainer.devices=4
  check: 'test: tests/runtime/test_distributed.py::test_the_readme_ddp_command_finishes'
- cmd: .venv/bin/torchrun --nnodes 2 --nproc-per-node 4 --node-rank $NODE_RANK --master-addr $HEAD --master-port 29500 -m src.train --config coinrun_dynamic.yaml trainer.accelerator=gpu trainer.devices=4 trainer.num_nodes=2
  check: 'test: tests/runtime/test_distributed.py::test_two_rank_cpu_run_with_default_settings'
- cmd: srun .venv/bin/python -m src.train --config coinrun_dynamic.yaml trainer.accelerator=gpu trainer.devices=4 trainer.num_nodes=2
  check: 'test: tests/test_slurm.py::test_a_two_device_cell_runs_as_two_tasks_joined_into_one_ddp_run'
docs/sweeps.md:
- cmd: .venv/bin/python -m tools.sweep --games coinrun,caveflyer --variants baseline,dynamic,control --seeds 4 --steps 50000000 --launcher local --jobs 2 [overrides]
  check: 'test: tests/test_sweep.py::test_signal_stops_the_sweep_and_the_rerun_resumes_the_killed_cell'
- cmd: .venv/bin/python -m tools.sweep --configs navigation_a3c,navigation_dynamic_a3c --seeds 3 --steps 6000000
  check: 'test: tests/test_sweep.py::test_signal_stops_the_sweep_and_the_rerun_resumes_the_killed_cell'
- cmd: .venv/bin/python -m tools.paper_table --sweep PARENT_RUN_ID --select-best
  check: 'test: tests/tools/test_paper_table.py::test_select_best_runs_on_the_navigation_runs_without_best_metrics'
- cmd: .venv/bin/python -m tools.sweep --games coinrun --variants baseline,dynamic,control --seeds 2 --steps 2048 --launcher local --jobs 2 env.num_envs=8 algo.num_steps=256 eval.num_episodes=8 eval.num_envs=8
  check: 'tiny: .venv/bin/python -m tools.sweep --games coinrun --variants baseline,dynamic --seeds 1 --steps 64 --launcher local --jobs 2 env.num_envs=2 algo.num_steps=16 algo.num_minibatches=2 algo.update_epochs=1 eval.num_episodes=1 eval.num_envs=1 eval.video_episodes=0 diagnostics.frame_figures=false trainer.torch_threads=1 trainer.progress_bar=false 2> sweep.err; cat sweep.err; .venv/bin/python -m tools.paper_table --sweep $(sed -n ''s/^parent run \([0-9a-f]*\):.*/\1/p'' sweep.err)'
- cmd: .venv/bin/python -m tools.paper_table --sweep PARENT_RUN_ID
  check: 'tiny: .venv/bin/python -m tools.sweep --games coinrun --variants baseline,dynamic --seeds 1 --steps 64 --launcher local --jobs 2 env.num_envs=2 algo.num_steps=16 algo.num_minibatches=2 algo.update_epochs=1 eval.num_episodes=1 eval.num_envs=1 eval.video_episodes=0 diagnostics.frame_figures=false trainer.torch_threads=1 trainer.progress_bar=false 2> sweep.err; cat sweep.err; .venv/bin/python -m tools.paper_table --sweep $(sed -n ''s/^parent run \([0-9a-f]*\):.*/\1/p'' sweep.err)'
- cmd: .venv/bin/python -m tools.sweep --games coinrun,caveflyer,plunder,bigfish,jumper,chaser,climber,dodgeball,fruitbot,bossfight --variants baseline,dynamic,control --seeds 4 --steps 50000000 --launcher slurm --partition gpu --gpus-per-task 1 --cpus-per-task 4 --mem 64G --time 4320 --jobs 40 --setup "source $PWD/.venv/bin/activate" trainer.devices=4 trainer.accelerator=gpu
  check: 'test: tests/test_sweep.py::test_slurm_submission_goes_through_sbatch'
- cmd: .venv/bin/python -m tools.sweep ...same arguments... --collect && .venv/bin/python -m tools.paper_table --sweep PARENT_RUN_ID
  check: 'test: tests/test_slurm.py::test_the_array_runs_every_cell_as_one_finished_child_and_collect_completes_the_parent'
- cmd: .venv/bin/python -m pytest -m slurm tests/test_slurm.py
  check: 'hours: starts a one-node SLURM on this machine as root (tools/slurm_local.sh: apt-get, munge, slurmd), which a check must not do to a shared machine; the SLURM paths are also covered with a fake sbatch in tests/test_sweep.py'
docs/testing.md:
- cmd: .venv/bin/python -m pytest
  check: 'hours: the whole default suite (about 14 min on 2 cores); .ci/run runs it on every CI run'
- cmd: .venv/bin/python -m pytest -m slow
  check: 'hours: the 30 slow tests (tens of minutes on 2 cores, the GPU check''s CPU dry run alone about 10); each slow test named in this registry is one of them'
- cmd: .venv/bin/python -m pytest -m slurm tests/test_slurm.py
  check: 'hours: starts a one-node SLURM on this machine as root (apt-get); see docs/sweeps.md''s line'
- cmd: .venv/bin/python -m tools.quality.planted_bugs
  check: 'tiny: .venv/bin/python -m tools.quality.planted_bugs 1'
- cmd: .venv/bin/pip install -e ".[mutation]" && .venv/bin/python -m tools.quality.mutation
  check: 'hours: mutation testing needs mutmut (the [mutation] extra, not in the test venv; installing it with pip install -e would re-point the shared venv); a full run takes about 30 min on 2 cores (the two module runs below about 3 and 25)'
- cmd: .venv/bin/python -m tools.quality.mutation report OUT_DIR
  check: 'hours: mutation testing needs mutmut (the [mutation] extra, not in the test venv; installing it with pip install -e would re-point the shared venv); a full run takes about 30 min on 2 cores (the two module runs below about 3 and 25)'
- cmd: git worktree add --detach ../before <commit>; cp tools/behaviour_check.py ../before/tools/
  check: 'tiny: git init -q && git add -A && git -c user.email=check@docs -c user.name=docs commit -qm clone && CLONE=$PWD && git worktree add -q --detach ../before HEAD && cp tools/behaviour_check.py ../before/tools/ && (cd ../before && "$CLONE"/.venv/bin/python -m tools.behaviour_check --runs multiscene --out $TMPDIR/before.json --data-dir "$CLONE"/data/nav_scenes) && .venv/bin/python -m tools.behaviour_check --runs multiscene --out $TMPDIR/after.json --data-dir data/nav_scenes && .venv/bin/python -m tools.behaviour_check --compare $TMPDIR/before.json $TMPDIR/after.json'
- cmd: (cd ../before && "$CLONE"/.venv/bin/python -m tools.behaviour_check --out /tmp/before.json --data-dir "$CLONE"/data/nav_scenes)
  check: 'tiny: git init -q && git add -A && git -c user.email=check@docs -c user.name=docs commit -qm clone && CLONE=$PWD && git worktree add -q --detach ../before HEAD && cp tools/behaviour_check.py ../before/tools/ && (cd ../before && "$CLONE"/.venv/bin/python -m tools.behaviour_check --runs multiscene --out $TMPDIR/before.json --data-dir "$CLONE"/data/nav_scenes) && .venv/bin/python -m tools.behaviour_check --runs multiscene --out $TMPDIR/after.json --data-dir data/nav_scenes && .venv/bin/python -m tools.behaviour_check --compare $TMPDIR/before.json $TMPDIR/after.json'
- cmd: .venv/bin/python -m tools.behaviour_check --out /tmp/after.json --data-dir data/nav_scenes
  check: 'tiny: git init -q && git add -A && git -c user.email=check@docs -c user.name=docs commit -qm clone && CLONE=$PWD && git worktree add -q --detach ../before HEAD && cp tools/behaviour_check.py ../before/tools/ && (cd ../before && "$CLONE"/.venv/bin/python -m tools.behaviour_check --runs multiscene --out $TMPDIR/before.json --data-dir "$CLONE"/data/nav_scenes) && .venv/bin/python -m tools.behaviour_check --runs multiscene --out $TMPDIR/after.json --data-dir data/nav_scenes && .venv/bin/python -m tools.behaviour_check --compare $TMPDIR/before.json $TMPDIR/after.json'
- cmd: .venv/bin/python -m tools.behaviour_check --compare /tmp/before.json /tmp/after.json
  check: 'tiny: git init -q && git add -A && git -c user.email=check@docs -c user.name=docs commit -qm clone && CLONE=$PWD && git worktree add -q --detach ../before HEAD && cp tools/behaviour_check.py ../before/tools/ && (cd ../before && "$CLONE"/.venv/bin/python -m tools.behaviour_check --runs multiscene --out $TMPDIR/before.json --data-dir "$CLONE"/data/nav_scenes) && .venv/bin/python -m tools.behaviour_check --runs multiscene --out $TMPDIR/after.json --data-dir data/nav_scenes && .venv/bin/python -m tools.behaviour_check --compare $TMPDIR/before.json $TMPDIR/after.json'
- cmd: .venv/bin/python -m tools.quality.mutation run "src.algos.base*" "src.algos.ppo*" "src.algos.a2c*" "src.algos.losses*" "src.rollout.returns*" "src.models.critics*"
  check: 'hours: mutation testing needs mutmut (the [mutation] extra, not in the test venv; installing it with pip install -e would re-point the shared venv); a full run takes about 30 min on 2 cores (the two module runs below about 3 and 25)'
- cmd: .venv/bin/python -m tools.quality.mutation run --max-children 1 "src.algos.a3c*" "src.algos.savn*" "src.algos.shared_adam*" "src.run.memory*" "src.precision*"
  check: 'hours: mutation testing needs mutmut (the [mutation] extra, not in the test venv; installing it with pip install -e would re-point the shared venv); a full run takes about 30 min on 2 cores (the two module runs below about 3 and 25)'
