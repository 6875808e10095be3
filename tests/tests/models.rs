//! prr.v1.Models: ListModels, GetModel, LoadModel, UnloadModel, ReloadModel.
use prr_proto::v1 as pb;
use prr_tests::{OBS, SHIPPED, TestDaemon, observations, root_with_test_model, save_test_model};
use tonic::Code;

use crate::policy::request;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn list_and_get_model_describe_the_manifest() {
    let root = root_with_test_model();
    save_test_model(root.path(), SHIPPED, 2, 2).unwrap();
    save_test_model(root.path(), "other", 3, 3).unwrap();
    let d = TestDaemon::start(root.path(), |_| {}).await;
    let mut m = d.models();
    let list = m.list_models(pb::ListModelsRequest {}).await.unwrap().into_inner().models;
    let names: Vec<&str> = list.iter().map(|x| x.name.as_str()).collect();
    assert_eq!(names, ["fetch-the-key", "other"]);
    assert_eq!((list[0].latest_version, list[0].versions.clone()), (2, vec![1, 2]));
    assert_eq!(list[0].tasks, ["key1", "key2"]);
    assert_eq!((list[0].observation_size, list[0].module_count), (27, 3));
    let got = m.get_model(pb::GetModelRequest { name: SHIPPED.into(), version: 0 }).await.unwrap().into_inner();
    assert_eq!((got.version, got.latest, got.observation_size), (2, true, 27));
    assert_eq!(
        got.action_space.and_then(|s| s.kind),
        Some(pb::action_space::Kind::Discrete(pb::DiscreteSpace { n: 4 }))
    );
    assert_eq!(got.module_order, ["L0", "L1.1", "L1.2"]);
    // Relative to the models root: no server path is sent.
    assert_eq!(got.path, format!("{SHIPPED}/2"));
    assert!(!got.path.contains(&*root.path().to_string_lossy()), "{}", got.path);
    assert_eq!(got.levels.len(), 2);
    assert_eq!(got.levels[0].modules[0].mask, ["key1", "key2"]);
    let l1: Vec<(&str, Vec<String>)> = got.levels[1].modules.iter().map(|x| (x.id.as_str(), x.mask.clone())).collect();
    assert_eq!(l1, [("L1.1", vec!["key1".to_string()]), ("L1.2", vec!["key2".to_string()])]);
    assert_eq!(got.levels[0].modules[0].hidden_sizes, [64, 64]);
    assert_eq!(got.tasks[0].weights, [0.6, 0.9, 0.0]);
    assert!((got.tasks[0].normalised_weights.iter().sum::<f32>() - 1.0).abs() < 1e-6);
    let p = got.provenance.unwrap();
    assert_eq!((p.seeds, p.notes.as_str()), (vec![2], "random test model"));
    let v1 = m.get_model(pb::GetModelRequest { name: SHIPPED.into(), version: 1 }).await.unwrap().into_inner();
    assert_eq!((v1.version, v1.latest), (1, false));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unload_and_load_change_what_is_served() {
    let root = root_with_test_model();
    save_test_model(root.path(), SHIPPED, 2, 2).unwrap();
    let d = TestDaemon::start(root.path(), |_| {}).await;
    let (mut m, mut p) = (d.models(), d.policy());
    let obs = observations(1, 1, OBS);
    let s = m.unload_model(pb::UnloadModelRequest { name: SHIPPED.into(), version: 2 }).await.unwrap().into_inner();
    assert_eq!((s.latest_version, s.versions.clone()), (1, vec![1]));
    assert_eq!(p.get_action(request("key1", &obs)).await.unwrap().into_inner().version, 1);
    // A rescan of everything does not bring back what was unloaded on purpose.
    m.reload_model(pb::ReloadModelRequest { name: String::new() }).await.unwrap();
    assert_eq!(p.get_action(request("key1", &obs)).await.unwrap().into_inner().version, 1);
    let s = m.load_model(pb::LoadModelRequest { name: SHIPPED.into(), version: 2 }).await.unwrap().into_inner();
    assert_eq!((s.latest_version, s.loaded.clone()), (2, vec![2]));
    m.unload_model(pb::UnloadModelRequest { name: SHIPPED.into(), version: 0 }).await.unwrap();
    let e = p.get_action(request("key1", &obs)).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    let e = m.unload_model(pb::UnloadModelRequest { name: SHIPPED.into(), version: 0 }).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    let s = m.load_model(pb::LoadModelRequest { name: SHIPPED.into(), version: 0 }).await.unwrap().into_inner();
    assert_eq!((s.latest_version, s.versions), (2, vec![1, 2]));
    assert_eq!(p.get_action(request("key1", &obs)).await.unwrap().into_inner().version, 2);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_broken_version_is_reported_and_changes_nothing() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |_| {}).await;
    let (mut m, mut p) = (d.models(), d.policy());
    // Version 2 with a corrupted module file.
    let dir = save_test_model(root.path(), SHIPPED, 2, 2).unwrap();
    std::fs::write(dir.join("L1.1.onnx"), b"not onnx").unwrap();
    let r = m.reload_model(pb::ReloadModelRequest { name: SHIPPED.into() }).await.unwrap().into_inner();
    let s = &r.models[0];
    assert_eq!((s.latest_version, s.versions.clone()), (1, vec![1]));
    assert_eq!(s.failures.len(), 1);
    assert_eq!(s.failures[0].version, 2);
    assert!(s.failures[0].reason.contains("L1.1.onnx"), "{}", s.failures[0].reason);
    let e = m.load_model(pb::LoadModelRequest { name: SHIPPED.into(), version: 2 }).await.unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition);
    assert!(e.message().contains("L1.1.onnx"), "{}", e.message());
    let obs = observations(1, 1, OBS);
    assert_eq!(p.get_action(request("key1", &obs)).await.unwrap().into_inner().version, 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_in_flight_finishes_on_the_version_it_started_on() {
    let root = root_with_test_model();
    save_test_model(root.path(), SHIPPED, 2, 2).unwrap();
    let d = TestDaemon::start(root.path(), |c| c.max_message_bytes = 64 << 20).await;
    let mut p = d.policy().max_decoding_message_size(64 << 20).max_encoding_message_size(64 << 20);
    let big = pb::GetActionsRequest {
        model: SHIPPED.into(),
        version: 1,
        task: "key1".into(),
        observations: observations(2, 100_000, OBS),
        ..Default::default()
    };
    let in_flight = tokio::spawn(async move { p.get_actions(big).await });
    d.wait_for_request_on(SHIPPED, 1).await;
    let mut m = d.models();
    m.unload_model(pb::UnloadModelRequest { name: SHIPPED.into(), version: 1 }).await.unwrap();
    let r = in_flight.await.unwrap().unwrap().into_inner();
    assert_eq!((r.version, r.actions.len()), (1, 100_000));
}
