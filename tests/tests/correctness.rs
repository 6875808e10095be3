//! The distribution the daemon serves (ONNX Runtime, micro-batched) equals the engine's `tch`
//! computation of log pi(a|s) within 1e-5, for every task and action. Uses the shipped model when
//! `models/fetch-the-key` exists, else a random model of its shape.
use prr_engine::artifact;
use prr_engine::space::Action;
use prr_proto::v1 as pb;
use prr_tests::{SHIPPED, TestDaemon, observations, root_with_test_model, shipped_models_root};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn served_log_probs_equal_the_tch_computation() {
    let fallback = root_with_test_model();
    let root = shipped_models_root().unwrap_or_else(|| fallback.path().to_path_buf());
    let d = TestDaemon::start(&root, |_| {}).await;
    let served = d.state.registry.resolve(SHIPPED, 0).unwrap();
    let model = artifact::load(&served.dir).unwrap();
    let stack = &model.stack;
    let n_actions = stack.action_space.output_size();
    let width = stack.observation_size;
    let n = 200;
    let mut obs = observations(11, n, width);
    // Edge rows: all zeros, large values.
    obs[..width].fill(0.0);
    obs[width..2 * width].fill(50.0);
    let mut p = d.policy();
    for task in &stack.tasks {
        let r = p
            .get_actions(pb::GetActionsRequest {
                model: SHIPPED.into(),
                version: model.version,
                task: task.name.clone(),
                observations: obs.clone(),
                include_distribution: true,
                seed: Some(5),
                greedy: false,
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(r.version, model.version);
        // Every action of every row.
        for a in 0..n_actions {
            let actions = vec![Action::Discrete(a); n];
            let want = prr_engine::torch::stack_log_probs(stack, &task.name, &obs, n, &actions).unwrap();
            for (row, (d, w)) in r.distributions.iter().zip(&want).enumerate() {
                let Some(pb::distribution::Kind::Categorical(c)) = &d.kind else { panic!("not categorical") };
                let max = c.logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let lse = max + c.logits.iter().map(|l| (l - max).exp()).sum::<f32>().ln();
                let got = c.logits[a] - lse;
                assert!((got - w).abs() < 1e-5, "task {} row {row} action {a}: served {got}, tch {w}", task.name);
            }
        }
        // And the sampled actions' reported log-probs.
        let sampled: Vec<Action> = r
            .actions
            .iter()
            .map(|x| match x.kind {
                Some(pb::action::Kind::Discrete(i)) => Action::Discrete(i as usize),
                ref other => panic!("{other:?}"),
            })
            .collect();
        let want = prr_engine::torch::stack_log_probs(stack, &task.name, &obs, n, &sampled).unwrap();
        for (row, (g, w)) in r.log_probs.iter().zip(&want).enumerate() {
            assert!((g - w).abs() < 1e-5, "task {} row {row}: served {g}, tch {w}", task.name);
        }
    }
}

/// A continuous model whose modules carry input normalisations (as Gaussian training leaves
/// them; L1.1 has none): 3 observations, 2 action numbers, two tasks with their own log-std.
fn continuous_model() -> artifact::Model {
    use prr_engine::mlp::{Activation, InputNorm, Mlp};
    use prr_engine::space::ActionSpace;
    use prr_engine::stack::{Module, Stack, Task};
    use rand::SeedableRng;
    let mut rng = prr_engine::env::Rng::seed_from_u64(21);
    let mut stack = Stack::new(3, ActionSpace::Continuous { dim: 2 });
    for (name, s) in [("a", -0.5), ("b", 0.3)] {
        stack.tasks.push(Task { name: name.into(), weights: vec![], log_std: Some(vec![s, s - 0.2]) });
    }
    for (i, id) in ["L0", "L1.1", "L1.2"].into_iter().enumerate() {
        let mut mlp = Mlp::orthogonal(&[3, 16, 16, 2], 1.0, Activation::Tanh, &mut rng);
        if id != "L1.1" {
            let k = i as f32;
            let norm = InputNorm { mean: vec![0.3 * k, -1.0, 2.0], std: vec![0.1, 0.5 + k, 3.0], clip: 10.0 };
            mlp.input_norm = Some(norm);
        }
        let mask = vec!["a".to_string(), "b".to_string()];
        stack.push_module(Module { level: u32::from(i > 0), id: id.into(), mask, mlp });
    }
    stack.tasks[0].weights = vec![0.7, 0.4, 0.0];
    stack.tasks[1].weights = vec![0.5, 0.0, 0.9];
    stack.validate().unwrap();
    artifact::Model { name: "pendulum-like".into(), version: 1, stack, provenance: Default::default() }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn served_gaussian_means_with_input_normalisation_equal_the_engine() {
    let root = tempfile::tempdir().unwrap();
    let model = continuous_model();
    artifact::save(&model, root.path()).unwrap();
    let d = TestDaemon::start(root.path(), |_| {}).await;
    let stack = &model.stack;
    let n = 100;
    // Observations in [-2, 2], then rows whose normalised values reach the clip (0.1 std).
    let mut obs = observations(3, n, 3);
    obs[..3].copy_from_slice(&[50.0, -50.0, 0.0]);
    let mut p = d.policy();
    for task in &stack.tasks {
        let want = stack.forward(&task.name, &obs, n).unwrap();
        for greedy in [true, false] {
            let r = p
                .get_actions(pb::GetActionsRequest {
                    model: model.name.clone(),
                    version: 1,
                    task: task.name.clone(),
                    observations: obs.clone(),
                    include_distribution: true,
                    seed: Some(9),
                    greedy,
                })
                .await
                .unwrap()
                .into_inner();
            let actions: Vec<Vec<f32>> = r
                .actions
                .iter()
                .map(|a| match &a.kind {
                    Some(pb::action::Kind::Continuous(c)) => c.values.clone(),
                    other => panic!("not continuous: {other:?}"),
                })
                .collect();
            for (row, d) in r.distributions.iter().enumerate() {
                let Some(pb::distribution::Kind::Gaussian(g)) = &d.kind else { panic!("not Gaussian") };
                assert_eq!(g.log_std, *task.log_std.as_ref().unwrap());
                for (j, m) in g.mean.iter().enumerate() {
                    let w = want[row * 2 + j];
                    assert!((m - w).abs() < 1e-5, "task {} row {row}: served mean {m}, engine {w}", task.name);
                    if greedy {
                        assert!((actions[row][j] - w).abs() < 1e-5, "greedy action is the mean");
                    }
                }
            }
            let sampled: Vec<Action> = actions.iter().map(|v| Action::Continuous(v.clone())).collect();
            let logp = prr_engine::torch::stack_log_probs(stack, &task.name, &obs, n, &sampled).unwrap();
            for (row, (g, w)) in r.log_probs.iter().zip(&logp).enumerate() {
                assert!((g - w).abs() < 1e-4, "task {} row {row}: served log-prob {g}, tch {w}", task.name);
            }
            if !greedy {
                // Sampled with the task's std: the actions spread around the means.
                let moved = actions.iter().flatten().zip(&want).filter(|(a, m)| (*a - *m).abs() > 1e-3).count();
                assert!(moved > n, "{moved} of {} numbers differ from the mean", 2 * n);
            }
        }
    }
}

/// `models/swimmer-gather/1`, `2` and `3`, what `make run` serves next to FetchTheKey: every
/// task's served means, on observations the environment of its provenance produces, equal the
/// engine's within 1e-5, and are 2 continuous numbers. Versions 1 and 3 have actions in units of
/// 50 torque (`torque_scale=50`), version 2 torques (the environment's default).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shipped_swimmer_gather_serves_continuous_means_equal_to_the_engine() {
    let root = prr_tests::workspace().join("models");
    let d = TestDaemon::start(&root, |_| {}).await;
    let mut p = d.policy();
    for (version, torque_scale) in [(1u32, Some("50")), (2, None), (3, Some("50"))] {
        let dir = root.join("swimmer-gather").join(version.to_string());
        let model = artifact::load(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
        served_means_equal_the_engines(&mut p, &model, version, torque_scale).await;
    }
}

async fn served_means_equal_the_engines(
    p: &mut prr_proto::v1::policy_client::PolicyClient<tonic::transport::Channel>,
    model: &artifact::Model,
    version: u32,
    torque_scale: Option<&str>,
) {
    let stack = &model.stack;
    let tasks: Vec<&str> = stack.tasks.iter().map(|t| t.name.as_str()).collect();
    assert_eq!(tasks, ["g22-r0", "g20-r3", "g18-r5"]);
    assert_eq!(
        (stack.observation_size, stack.action_space),
        (33, prr_engine::space::ActionSpace::Continuous { dim: 2 })
    );
    for task in &stack.tasks {
        let spec = &model.provenance.environments[&task.name];
        assert_eq!(spec.params.get("torque_scale").map(String::as_str), torque_scale, "v{version} {}", task.name);
        // 20 observations of the task's own environment, stepped with the engine's means.
        let mut env = spec.make().unwrap();
        let mut rng = <prr_engine::env::Rng as rand::SeedableRng>::seed_from_u64(5);
        let mut o = vec![0.0f32; 33];
        env.reset(&mut rng, &mut o);
        let mut obs = Vec::new();
        for _ in 0..20 {
            obs.extend_from_slice(&o);
            let mean = stack.forward(&task.name, &o, 1).unwrap();
            env.step(&Action::Continuous(mean), &mut rng, &mut o);
        }
        let n = obs.len() / 33;
        assert_eq!(n, 20);
        let want = stack.forward(&task.name, &obs, n).unwrap();
        let r = p
            .get_actions(pb::GetActionsRequest {
                model: "swimmer-gather".into(),
                version,
                task: task.name.clone(),
                observations: obs.clone(),
                include_distribution: false,
                seed: None,
                greedy: true,
            })
            .await
            .unwrap()
            .into_inner();
        for (row, a) in r.actions.iter().enumerate() {
            let Some(pb::action::Kind::Continuous(c)) = &a.kind else { panic!("{}: not continuous: {a:?}", task.name) };
            assert_eq!(c.values.len(), 2);
            for (j, v) in c.values.iter().enumerate() {
                let w = want[row * 2 + j];
                assert!((v - w).abs() < 1e-5, "v{version} {} row {row}: served {v}, engine {w}", task.name);
            }
        }
    }
}
