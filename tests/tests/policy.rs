//! prr.v1.Policy: GetAction, GetActions, StreamActions; greedy and seeded sampling; per-task
//! weights in shared batches.
use prr_proto::v1 as pb;
use prr_tests::{OBS, SHIPPED, TestDaemon, observations, root_with_test_model};
use tokio_stream::StreamExt;

pub fn request(task: &str, obs: &[f32]) -> pb::GetActionRequest {
    pb::GetActionRequest { model: SHIPPED.into(), task: task.into(), observation: obs.to_vec(), ..Default::default() }
}

pub fn discrete(a: &Option<pb::Action>) -> u32 {
    match a.as_ref().and_then(|a| a.kind.as_ref()) {
        Some(pb::action::Kind::Discrete(i)) => *i,
        other => panic!("not a discrete action: {other:?}"),
    }
}

fn log_softmax(logits: &[f32]) -> Vec<f32> {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let lse = max + logits.iter().map(|l| (l - max).exp()).sum::<f32>().ln();
    logits.iter().map(|l| l - lse).collect()
}

fn logits(d: &Option<pb::Distribution>) -> Vec<f32> {
    match d.as_ref().and_then(|d| d.kind.as_ref()) {
        Some(pb::distribution::Kind::Categorical(c)) => c.logits.clone(),
        other => panic!("not a categorical distribution: {other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn get_action_reports_action_log_prob_version_and_weights() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |_| {}).await;
    let mut policy = d.policy();
    let obs = observations(1, 1, OBS);
    for (task, want_weights) in [("key1", [0.4f32, 0.6, 0.0]), ("key2", [0.5 / 1.3, 0.0, 0.8 / 1.3])] {
        let r = policy
            .get_action(pb::GetActionRequest { greedy: true, include_distribution: true, ..request(task, &obs) })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(r.version, 1);
        assert_eq!(r.weights.len(), 3);
        for (w, want) in r.weights.iter().zip(want_weights) {
            assert!((w - want).abs() < 1e-6, "{task}: weights {:?}", r.weights);
        }
        let logits = logits(&r.distribution);
        assert_eq!(logits.len(), 4);
        let a = discrete(&r.action) as usize;
        let best = (0..4).max_by(|&i, &j| logits[i].total_cmp(&logits[j])).unwrap();
        assert_eq!(a, best, "greedy is the argmax of {logits:?}");
        assert!((r.log_prob - log_softmax(&logits)[a]).abs() < 1e-5);
        // Without include_distribution there is none.
        let r = policy.get_action(request(task, &obs)).await.unwrap().into_inner();
        assert!(r.distribution.is_none());
        assert!(discrete(&r.action) < 4 && r.log_prob <= 0.0);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_same_seed_gives_the_same_action() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |_| {}).await;
    let mut policy = d.policy();
    let obs = observations(2, 1, OBS);
    let mut seen = std::collections::BTreeSet::new();
    for seed in 0..40u64 {
        let ask = || pb::GetActionRequest { seed: Some(seed), ..request("key2", &obs) };
        let a = policy.get_action(ask()).await.unwrap().into_inner();
        let b = policy.get_action(ask()).await.unwrap().into_inner();
        assert_eq!(a.action, b.action, "seed {seed}");
        assert_eq!(a.log_prob, b.log_prob);
        seen.insert(discrete(&a.action));
    }
    assert!(seen.len() >= 2, "40 seeds all sampled {seen:?}: sampling ignores the seed");
    // A batch with a seed is reproducible too, and its rows are not all the same draw.
    let batch = pb::GetActionsRequest {
        model: SHIPPED.into(),
        task: "key1".into(),
        observations: observations(3, 64, OBS),
        seed: Some(99),
        ..Default::default()
    };
    let a = policy.get_actions(batch.clone()).await.unwrap().into_inner();
    let b = policy.get_actions(batch).await.unwrap().into_inner();
    assert_eq!(a.actions, b.actions);
    assert_eq!(a.log_probs, b.log_probs);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn get_actions_answers_each_row_as_get_action_does() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |_| {}).await;
    let mut policy = d.policy();
    let n = 50;
    let obs = observations(4, n, OBS);
    let r = policy
        .get_actions(pb::GetActionsRequest {
            model: SHIPPED.into(),
            version: 1,
            task: "key2".into(),
            observations: obs.clone(),
            greedy: true,
            include_distribution: true,
            seed: None,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!((r.actions.len(), r.log_probs.len(), r.distributions.len(), r.version), (n, n, n, 1));
    for (i, row) in obs.chunks(OBS).enumerate() {
        let one = policy
            .get_action(pb::GetActionRequest { greedy: true, include_distribution: true, ..request("key2", row) })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(Some(r.actions[i].clone()), one.action, "row {i}");
        assert!((r.log_probs[i] - one.log_prob).abs() < 1e-6);
        assert_eq!(Some(r.distributions[i].clone()), one.distribution);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stream_actions_answers_in_order_across_tasks() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |_| {}).await;
    let mut policy = d.policy();
    let n = 60;
    let obs = observations(5, n, OBS);
    let requests: Vec<pb::GetActionRequest> = obs
        .chunks(OBS)
        .enumerate()
        .map(|(i, row)| pb::GetActionRequest {
            greedy: true,
            include_distribution: true,
            ..request(if i % 3 == 0 { "key1" } else { "key2" }, row)
        })
        .collect();
    let mut want = Vec::new();
    for r in &requests {
        want.push(policy.get_action(r.clone()).await.unwrap().into_inner());
    }
    // Everything is sent at once: the daemon pipelines and batches the stream's requests.
    let mut responses = policy.stream_actions(tokio_stream::iter(requests.clone())).await.unwrap().into_inner();
    let mut got = Vec::new();
    while let Some(r) = responses.next().await {
        got.push(r.unwrap());
    }
    assert_eq!(got.len(), n);
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert_eq!(g.action, w.action, "response {i}");
        assert_eq!(g.weights, w.weights, "response {i} has the weights of its own task");
        assert_eq!(g.distribution, w.distribution, "response {i}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_requests_of_different_tasks_get_their_own_weights() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |c| c.batch.max_queue_delay = std::time::Duration::from_millis(2)).await;
    let obs = observations(6, 1, OBS);
    let mut tasks = Vec::new();
    for i in 0..64 {
        let mut policy = d.policy();
        let task = if i % 2 == 0 { "key1" } else { "key2" };
        let req = pb::GetActionRequest { greedy: true, include_distribution: true, ..request(task, &obs) };
        tasks.push(tokio::spawn(async move { (task, policy.get_action(req).await.unwrap().into_inner()) }));
    }
    let mut by_task = std::collections::BTreeMap::new();
    for t in tasks {
        let (task, r) = t.await.unwrap();
        let first = by_task.entry(task).or_insert_with(|| r.clone());
        assert_eq!(first.distribution, r.distribution, "{task}: one observation, one distribution");
        assert_eq!(first.weights, r.weights);
    }
    assert_ne!(by_task["key1"].distribution, by_task["key2"].distribution);
}
