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
