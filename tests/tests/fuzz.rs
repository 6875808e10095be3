//! A structure-aware fuzz test of every method of every service in the daemon's descriptors
//! (`prr.v1`, gRPC health and reflection), against a real `prrd serve` process: requests built
//! from the descriptors, mutations of valid requests, merged and corrupted encodings and raw
//! bytes, with the admin token, the policy token, a wrong token or none. Pass: the process stays
//! up and serves, every call answers before its deadline, no call answers INTERNAL or UNKNOWN
//! unless its body does not decode, every OK response decodes as the method's output type, and
//! every job accepted along the way is cancelled and ends. `PRR_FUZZ_CALLS` (1000) and
//! `PRR_FUZZ_SEED` (9) choose the run; a failure prints the method, token and body to replay.
use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::Path;
use std::time::{Duration, Instant};

use prost::Message as _;
use prost::bytes::Bytes;
use prost_reflect::{DynamicMessage, MessageDescriptor, MethodDescriptor};
use prr_proto::v1 as pb;
use prr_tests::fuzz::{self, Gen, RawCodec};
use prr_tests::{OBS, SHIPPED, observations, root_with_test_model};
use rand::Rng as _;
use rand::seq::IndexedRandom as _;
use tonic::Code;
use tonic::codegen::http::uri::PathAndQuery;
use tonic::transport::Channel;

use crate::process::Prrd;

/// Every call's deadline (sent as `grpc-timeout`); the client gives up 2 s later.
const DEADLINE: Duration = Duration::from_secs(10);
/// The daemon's message limit in this test, so that oversize messages are cheap to send.
const MAX_MESSAGE_BYTES: &str = "1048576";
const POLICY_TOKEN: &str = "fuzz-policy-token-0123456789";

/// The token a call carries.
#[derive(Debug, Clone, Copy)]
enum Token {
    Admin,
    Policy,
    Wrong,
    None,
}

/// How a call's body was made; only damaged bodies may be undecodable.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Class {
    Valid,
    Generated,
    Mutated,
    Merged,
    Corrupted,
    Raw,
}

/// One call to make.
struct Case {
    method: MethodDescriptor,
    token: Token,
    class: Class,
    bodies: Vec<Bytes>,
}

impl std::fmt::Debug for Case {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let bodies: Vec<String> = self.bodies.iter().map(|b| hex(&b[..b.len().min(512)])).collect();
        write!(
            f,
            "{} token {:?} {:?} bodies (hex, first 512 bytes) {bodies:?}",
            self.method.full_name(),
            self.token,
            self.class
        )
    }
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn path(m: &MethodDescriptor) -> PathAndQuery {
    PathAndQuery::try_from(format!("/{}/{}", m.parent_service().full_name(), m.name())).expect("a valid path")
}

fn request<T>(body: T, token: Option<&str>) -> tonic::Request<T> {
    let mut r = tonic::Request::new(body);
    r.set_timeout(DEADLINE);
    if let Some(v) = token.and_then(|t| format!("Bearer {t}").parse().ok()) {
        r.metadata_mut().insert("authorization", v);
    }
    r
}

/// Makes the call; returns the response bodies (a server stream only up to its first message:
/// health and job watches never end by themselves).
async fn call(
    channel: Channel,
    m: &MethodDescriptor,
    token: Option<&str>,
    bodies: Vec<Bytes>,
) -> Result<Vec<Bytes>, tonic::Status> {
    let mut grpc = tonic::client::Grpc::new(channel).max_decoding_message_size(64 << 20);
    grpc.ready().await.map_err(|e| tonic::Status::unavailable(format!("not ready: {e}")))?;
    let first = bodies.first().cloned().unwrap_or_default();
    match (m.is_client_streaming(), m.is_server_streaming()) {
        (false, false) => Ok(vec![grpc.unary(request(first, token), path(m), RawCodec).await?.into_inner()]),
        (false, true) => {
            let mut s = grpc.server_streaming(request(first, token), path(m), RawCodec).await?.into_inner();
            Ok(s.message().await?.into_iter().collect())
        }
        (true, false) => {
            let r = request(tokio_stream::iter(bodies), token);
            Ok(vec![grpc.client_streaming(r, path(m), RawCodec).await?.into_inner()])
        }
        (true, true) => {
            // The client has closed its side: the server must end the stream.
            let mut s =
                grpc.streaming(request(tokio_stream::iter(bodies), token), path(m), RawCodec).await?.into_inner();
            let mut out = Vec::new();
            while let Some(b) = s.message().await? {
                out.push(b);
            }
            Ok(out)
        }
    }
}

/// The longest status message a method may answer, in bytes: the daemon's own services cut
/// theirs (`api::status`), and the call layer every other.
fn max_status_message(m: &MethodDescriptor) -> usize {
    if m.parent_service().package_name() == "prr.v1" {
        prr_server::api::status::MAX_MESSAGE_BYTES + '…'.len_utf8()
    } else {
        prr_server::api::layer::MAX_GRPC_MESSAGE + '…'.len_utf8()
    }
}

/// Judges one answer by the pass criteria; `Err` says what is wrong.
fn judge(case: &Case, served: bool, answer: &Result<Vec<Bytes>, tonic::Status>) -> Result<(), String> {
    match answer {
        Ok(responses) => {
            let output = case.method.output();
            match responses.iter().find(|r| !fuzz::decodes(&output, r)) {
                Some(r) => Err(format!("an OK response does not decode as {}: {}", output.full_name(), hex(r))),
                None => Ok(()),
            }
        }
        // Names echoed in errors are cut, so that no caller's 5,000-character name comes back.
        Err(s) if s.message().len() > max_status_message(&case.method) => Err(format!(
            "a {}-byte status message: {}…",
            s.message().len(),
            s.message().chars().take(200).collect::<String>()
        )),
        Err(s) => match s.code() {
            // tonic's codec answers INTERNAL for a body that does not decode (the gRPC rule).
            Code::Internal | Code::Unknown => {
                let undecodable = s.message().starts_with("failed to decode Protobuf message");
                if undecodable && matches!(case.class, Class::Corrupted | Class::Raw) {
                    Ok(())
                } else {
                    Err(format!("{:?} for a decodable request: {}", s.code(), s.message()))
                }
            }
            Code::Unimplemented if served => Err(format!("UNIMPLEMENTED from a served service: {}", s.message())),
            Code::DeadlineExceeded => {
                Err(format!("DEADLINE_EXCEEDED (the {DEADLINE:?} deadline passed): {}", s.message()))
            }
            _ => Ok(()),
        },
    }
}

/// The services the daemon serves: those its health service knows (reflection lists every
/// service of its descriptors, served or not), and health and reflection themselves.
async fn served_services(channel: Channel, services: &[String]) -> HashSet<String> {
    let mut h = tonic_health::pb::health_client::HealthClient::new(channel);
    let mut served: HashSet<String> =
        ["grpc.health.v1.Health", "grpc.reflection.v1.ServerReflection", "grpc.reflection.v1alpha.ServerReflection"]
            .map(String::from)
            .into();
    for s in services {
        if h.check(tonic_health::pb::HealthCheckRequest { service: s.clone() }).await.is_ok() {
            served.insert(s.clone());
        }
    }
    served
}

/// Names the daemon knows, so that random requests reach past the first check.
const KNOWN: &[&str] = &[
    SHIPPED,
    "key1",
    "key2",
    "key3",
    "fetch-the-key",
    "cartpole",
    "keys",
    "max_steps",
    "scale_rewards",
    "1",
    "2",
    "3",
    "8",
    "0",
    "num_envs",
    "num_steps",
    "epochs",
    "minibatches",
    "hidden",
    "learning_rate",
    "gamma",
    "entropy_coef",
    "weight_lr_scale",
    "activation",
    "tanh",
    "fetch-the-key-scratch",
    "fetch-the-key-l0-only",
    "prr.v1.Policy",
    "prr.v1.Training",
    "grpc.health.v1.Health",
    "prr/v1/policy.proto",
    "prr.v1.GetActionRequest",
    "new-model",
];

fn tiny_hyperparameters() -> prost_types::Struct {
    let n = |x: f64| prost_types::Value { kind: Some(prost_types::value::Kind::NumberValue(x)) };
    let hidden = prost_types::ListValue { values: vec![n(8.0)] };
    let fields = [
        ("num_envs", n(2.0)),
        ("num_steps", n(16.0)),
        ("epochs", n(1.0)),
        ("minibatches", n(1.0)),
        ("hidden", prost_types::Value { kind: Some(prost_types::value::Kind::ListValue(hidden)) }),
    ];
    prost_types::Struct { fields: fields.into_iter().map(|(k, v)| (k.to_string(), v)).collect() }
}

/// Valid requests of the methods that have them, as encoded messages by method name; mutations
/// start from these. A method without one (a new one) is fuzzed from generated messages only.
fn templates() -> HashMap<&'static str, Vec<Vec<u8>>> {
    let obs = observations(1, 3, OBS);
    let act = pb::GetActionRequest {
        model: SHIPPED.into(),
        task: "key1".into(),
        observation: obs[..OBS].to_vec(),
        seed: Some(1),
        ..Default::default()
    };
    let acts = pb::GetActionsRequest {
        model: SHIPPED.into(),
        task: "key2".into(),
        observations: obs,
        include_distribution: true,
        ..Default::default()
    };
    let env = |keys: &str| {
        Some(pb::Environment { id: "fetch-the-key".into(), params: [("keys".into(), keys.into())].into() })
    };
    // Short and long jobs: some end by themselves, some are still queued or running at the end.
    let transfer = |task: &str, episodes| pb::SubmitJobRequest {
        kind: pb::JobKind::TransferResidual as i32,
        base_model: SHIPPED.into(),
        environment: env("3"),
        task: task.into(),
        episodes,
        hyperparameters: Some(tiny_hyperparameters()),
        ..Default::default()
    };
    let acquire = |model: &str, episodes| pb::SubmitJobRequest {
        kind: pb::JobKind::Acquire as i32,
        model: model.into(),
        tasks: vec![pb::TaskSpec { name: "key1".into(), environment: env("1") }],
        masks: vec![pb::MaskSpec { level: 0, tasks: vec!["key1".into()], episodes }],
        hyperparameters: Some(tiny_hyperparameters()),
        ..Default::default()
    };
    let jobs = vec![
        transfer("key3", 40).encode_to_vec(),
        transfer("key4", 100_000).encode_to_vec(),
        transfer("key5", 100_000).encode_to_vec(),
        acquire("new-model", 20).encode_to_vec(),
        acquire("new-model-2", 100_000).encode_to_vec(),
    ];
    let id = |id: &str| pb::GetJobRequest { id: id.into() }.encode_to_vec();
    let health = tonic_health::pb::HealthCheckRequest { service: "prr.v1.Policy".into() }.encode_to_vec();
    let list = tonic_reflection::pb::v1::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(
            tonic_reflection::pb::v1::server_reflection_request::MessageRequest::FileContainingSymbol(
                "prr.v1.Policy".into(),
            ),
        ),
    }
    .encode_to_vec();
    let model = pb::GetModelRequest { name: SHIPPED.into(), version: 0 }.encode_to_vec();
    HashMap::from([
        ("prr.v1.Policy.GetAction", vec![act.encode_to_vec()]),
        ("prr.v1.Policy.StreamActions", vec![act.encode_to_vec()]),
        ("prr.v1.Policy.GetActions", vec![acts.encode_to_vec()]),
        ("prr.v1.Models.GetModel", vec![model.clone()]),
        ("prr.v1.Models.LoadModel", vec![model.clone()]),
        ("prr.v1.Models.UnloadModel", vec![model.clone()]),
        ("prr.v1.Models.ReloadModel", vec![pb::ReloadModelRequest { name: SHIPPED.into() }.encode_to_vec()]),
        ("prr.v1.Training.SubmitJob", jobs),
        ("prr.v1.Training.GetJob", vec![id("1")]),
        ("prr.v1.Training.CancelJob", vec![id("2")]),
        ("prr.v1.Training.ResumeJob", vec![id("3")]),
        ("prr.v1.Training.WatchJob", vec![id("1")]),
        (
            "prr.v1.Training.ListJobs",
            vec![pb::ListJobsRequest { states: vec![2], page_size: 10, ..Default::default() }.encode_to_vec()],
        ),
        ("grpc.health.v1.Health.Check", vec![health.clone()]),
        ("grpc.health.v1.Health.Watch", vec![health]),
        ("grpc.reflection.v1.ServerReflection.ServerReflectionInfo", vec![list.clone()]),
        ("grpc.reflection.v1alpha.ServerReflection.ServerReflectionInfo", vec![list]),
    ])
}

/// Builds one body of `input` of the given class.
fn body(g: &mut Gen, input: &MessageDescriptor, template: Option<&Vec<u8>>, class: Class) -> Bytes {
    let valid = || template.and_then(|t| DynamicMessage::decode(input.clone(), &t[..]).ok());
    match class {
        Class::Valid => valid().map_or_else(|| g.message(input).encode_to_vec().into(), |m| m.encode_to_vec().into()),
        Class::Generated => g.message(input).encode_to_vec().into(),
        Class::Mutated => {
            let mut m = valid().unwrap_or_else(|| g.message(input));
            g.mutate(&mut m);
            m.encode_to_vec().into()
        }
        Class::Merged => {
            let first = valid().unwrap_or_else(|| g.message(input));
            fuzz::merged(&first, &g.message(input))
        }
        Class::Corrupted => {
            let m = valid().unwrap_or_else(|| g.message(input));
            g.corrupt(&m.encode_to_vec())
        }
        Class::Raw => g.random_bytes(),
    }
}

/// A random case for one of `methods`.
fn case(g: &mut Gen, methods: &[MethodDescriptor], templates: &HashMap<&str, Vec<Vec<u8>>>) -> Case {
    let method = methods.choose(&mut g.rng).expect("at least one method").clone();
    let token = *[Token::Admin, Token::Admin, Token::Admin, Token::Policy, Token::Wrong, Token::None]
        .choose(&mut g.rng)
        .unwrap_or(&Token::Admin);
    let class = match g.rng.random_range(0..100) {
        0..12 => Class::Valid,
        12..40 => Class::Generated,
        40..72 => Class::Mutated,
        72..82 => Class::Merged,
        82..92 => Class::Corrupted,
        _ => Class::Raw,
    };
    let n = if method.is_client_streaming() { g.rng.random_range(0..=4) } else { 1 };
    let input = method.input();
    let list = templates.get(method.full_name());
    let bodies = (0..n)
        .map(|_| {
            let template = list.and_then(|l| l.choose(&mut g.rng));
            body(g, &input, template, class)
        })
        .collect();
    Case { method, token, class, bodies }
}

/// The job id in a SubmitJob response.
fn job_id(method: &MethodDescriptor, responses: &[Bytes]) -> Option<String> {
    let r = DynamicMessage::decode(method.output(), responses.first()?.clone()).ok()?;
    r.get_field_by_name("id").and_then(|v| v.as_str().map(String::from))
}

/// The running daemon under fuzzing, with what the test needs to talk to it.
struct Target {
    prrd: Prrd,
    channel: Channel,
    admin: String,
    served: HashSet<String>,
}

async fn start(root: &Path, data: &Path, services: &[String]) -> Target {
    let policy_file = data.join("policy.token");
    std::fs::write(&policy_file, POLICY_TOKEN).unwrap();
    std::fs::set_permissions(&policy_file, std::os::unix::fs::PermissionsExt::from_mode(0o600)).unwrap();
    let state = data.join("state");
    let policy = policy_file.display().to_string();
    let env = [
        ("PRRD_POLICY_TOKEN_FILE", policy.as_str()),
        ("PRRD_MAX_MESSAGE_BYTES", MAX_MESSAGE_BYTES),
        ("PRRD_JOB_CHECKPOINT_SECS", "1"),
    ];
    let mut prrd = Prrd::start_with(root, &state, &env);
    let addr = prrd.wait_for("prrd serving", "listen");
    let channel = prr_client::connect(&addr).await.expect("prrd answers");
    let admin =
        std::fs::read_to_string(state.join(prr_server::api::auth::ADMIN_TOKEN_FILE)).unwrap().trim().to_string();
    let served = served_services(channel.clone(), services).await;
    Target { prrd, channel, admin, served }
}

impl Target {
    fn token(&self, t: Token, g: &mut Gen) -> Option<String> {
        match t {
            Token::Admin => Some(self.admin.clone()),
            Token::Policy => Some(POLICY_TOKEN.into()),
            Token::Wrong => Some(if g.rng.random_bool(0.5) { format!("{}x", self.admin) } else { g.string() }),
            Token::None => None,
        }
    }

    /// Makes the call and judges it; returns the answer, or what was wrong.
    async fn run(&mut self, case: &Case, token: Option<String>) -> Result<Result<Vec<Bytes>, tonic::Status>, String> {
        let served = self.served.contains(case.method.parent_service().full_name());
        let answer = call(self.channel.clone(), &case.method, token.as_deref(), case.bodies.clone());
        let answer = match tokio::time::timeout(DEADLINE + Duration::from_secs(2), answer).await {
            Ok(a) => a,
            Err(_) => return Err(format!("no answer within {:?}", DEADLINE + Duration::from_secs(2))),
        };
        if !self.prrd.is_alive() {
            return Err(format!("prrd died; its log ends:\n{}", tail(self.prrd.log())));
        }
        judge(case, served, &answer)?;
        Ok(answer)
    }
}

/// Writes a failing case's bodies to `$PRR_FUZZ_DUMP/call-<i>-<n>.bin`, when that is set.
fn dump(i: u64, c: &Case) {
    if let Some(dir) = std::env::var_os("PRR_FUZZ_DUMP") {
        for (n, b) in c.bodies.iter().enumerate() {
            let _ = std::fs::write(Path::new(&dir).join(format!("call-{i}-{n}.bin")), b);
        }
    }
}

fn tail(log: &[String]) -> String {
    log[log.len().saturating_sub(20)..].join("\n")
}

fn env_number(name: &str, default: u64) -> u64 {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// Inputs with which the fuzzing found bugs, by name: each call and the code it must answer.
fn regressions() -> Vec<(&'static str, &'static str, Vec<u8>, Code)> {
    let nan = prost_types::Value { kind: Some(prost_types::value::Kind::NumberValue(f64::NAN)) };
    let hyperparameters = prost_types::Struct { fields: [("é".repeat(5000), nan)].into() };
    let job = pb::SubmitJobRequest { hyperparameters: Some(hyperparameters), ..Default::default() };
    let job = pb::SubmitJobRequest { kind: pb::JobKind::PpoScratch as i32, ..job };
    let model = pb::GetModelRequest { name: format!("`{}`", "b".repeat(5000)), version: 0 };
    let symbol = tonic_reflection::pb::v1::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(
            tonic_reflection::pb::v1::server_reflection_request::MessageRequest::FileContainingSymbol("a".repeat(5000)),
        ),
    };
    vec![
        // A NaN under a 5,000-character key: the key came back unquoted, uncut, 30 kB once
        // percent-encoded, and the client saw an HTTP/2 protocol error instead of the status.
        (
            "a_non_finite_hyperparameter_under_a_long_key",
            "prr.v1.Training.SubmitJob",
            job.encode_to_vec(),
            Code::InvalidArgument,
        ),
        // A name in backquotes hid from the rule that cuts quoted names: a 5 kB message.
        ("a_long_model_name_in_backquotes", "prr.v1.Models.GetModel", model.encode_to_vec(), Code::NotFound),
        // Reflection repeated the whole symbol asked for: a 5 kB message (now cut by the layer).
        (
            "a_long_reflection_symbol",
            "grpc.reflection.v1.ServerReflection.ServerReflectionInfo",
            symbol.encode_to_vec(),
            Code::NotFound,
        ),
    ]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn inputs_the_fuzzing_found_bugs_with_are_answered_properly() {
    let root = root_with_test_model();
    let data = tempfile::tempdir().unwrap();
    let pool = fuzz::descriptor_pool().expect("the descriptor sets decode");
    let services: Vec<String> = pool.services().map(|s| s.full_name().to_string()).collect();
    let mut t = start(root.path(), data.path(), &services).await;
    let mut failures = Vec::new();
    for (name, full_name, body, want) in regressions() {
        let method = pool.services().flat_map(|s| s.methods().collect::<Vec<_>>()).find(|m| m.full_name() == full_name);
        let method = method.unwrap_or_else(|| panic!("{name}: no method {full_name}"));
        let c = Case { method, token: Token::Admin, class: Class::Generated, bodies: vec![body.into()] };
        let token = Some(t.admin.clone());
        match t.run(&c, token).await {
            Ok(answer) if answer.as_ref().map_or_else(|s| s.code(), |_| Code::Ok) == want => {}
            Ok(answer) => failures.push(format!("{name}: not {want:?}: {answer:?}")),
            Err(why) => failures.push(format!("{name}: {why}")),
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    still_serves(&mut t).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_method_survives_random_requests() {
    let (calls, seed) = (env_number("PRR_FUZZ_CALLS", 1000), env_number("PRR_FUZZ_SEED", 9));
    let root = root_with_test_model();
    let data = tempfile::tempdir().unwrap();
    let pool = fuzz::descriptor_pool().expect("the descriptor sets decode");
    let services: Vec<String> = pool.services().map(|s| s.full_name().to_string()).collect();
    let mut t = start(root.path(), data.path(), &services).await;
    let methods: Vec<MethodDescriptor> = pool.services().flat_map(|s| s.methods().collect::<Vec<_>>()).collect();
    for s in ["prr.v1.Policy", "prr.v1.Models", "prr.v1.Training", "grpc.health.v1.Health"] {
        assert!(t.served.contains(s), "{s} is not served: {:?}", t.served);
    }
    let templates = templates();
    let mut g = Gen::new(seed, KNOWN);
    let (mut failures, mut jobs) = (Vec::new(), Vec::new());
    let mut codes: BTreeMap<(String, String), usize> = BTreeMap::new();
    let started = Instant::now();
    for i in 0..calls {
        let c = case(&mut g, &methods, &templates);
        let token = t.token(c.token, &mut g);
        match t.run(&c, token).await {
            Ok(answer) => {
                let code = answer.as_ref().map_or_else(|s| format!("{:?}", s.code()), |_| "Ok".into());
                *codes.entry((c.method.full_name().to_string(), code.clone())).or_default() += 1;
                if c.method.full_name() == "prr.v1.Training.SubmitJob" && code == "Ok" {
                    jobs.extend(job_id(&c.method, answer.as_deref().unwrap_or_default()));
                }
            }
            Err(why) => {
                dump(i, &c);
                failures.push(format!("call {i}: {why}\n  replay: {c:?}"));
            }
        }
        if !t.prrd.is_alive() {
            break;
        }
    }
    let elapsed = started.elapsed();
    println!(
        "fuzz: {calls} calls (seed {seed}) in {elapsed:.1?}; {} jobs accepted; answers by method and code:",
        jobs.len()
    );
    for ((m, code), n) in &codes {
        println!("  {m} {code}: {n}");
    }
    assert!(failures.is_empty(), "{} of {calls} calls failed:\n{}", failures.len(), failures.join("\n"));
    assert!(!jobs.is_empty(), "no job was accepted: the end of the test would check nothing");
    still_serves(&mut t).await;
    every_job_ends(&t, &jobs).await;
}

/// The process is alive, healthy, and serves the model after a rescan.
async fn still_serves(t: &mut Target) {
    assert!(t.prrd.is_alive(), "prrd died:\n{}", tail(t.prrd.log()));
    let mut h = tonic_health::pb::health_client::HealthClient::new(t.channel.clone());
    let status =
        h.check(tonic_health::pb::HealthCheckRequest { service: String::new() }).await.expect("health answers");
    assert_eq!(status.into_inner().status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);
    let admin = prr_client::BearerToken::new(&t.admin).unwrap();
    let authed = tonic::service::interceptor::InterceptedService::new(t.channel.clone(), admin);
    let mut m = pb::models_client::ModelsClient::new(authed.clone());
    m.reload_model(pb::ReloadModelRequest { name: String::new() }).await.expect("ReloadModel answers");
    m.load_model(pb::LoadModelRequest { name: SHIPPED.into(), version: 0 }).await.expect("the model loads again");
    let obs = observations(2, 1, OBS);
    let r = pb::GetActionRequest { model: SHIPPED.into(), task: "key1".into(), observation: obs, ..Default::default() };
    pb::policy_client::PolicyClient::new(authed).get_action(r).await.expect("GetAction answers after the fuzzing");
}

/// Cancels every job the fuzzing got accepted (and any other still open); each ends.
async fn every_job_ends(t: &Target, accepted: &[String]) {
    let admin = prr_client::BearerToken::new(&t.admin).unwrap();
    let mut c = pb::training_client::TrainingClient::new(tonic::service::interceptor::InterceptedService::new(
        t.channel.clone(),
        admin,
    ));
    let listed = c.list_jobs(pb::ListJobsRequest::default()).await.expect("ListJobs answers").into_inner().jobs;
    for id in accepted {
        assert!(listed.iter().any(|j| &j.id == id), "accepted job {id} is not listed");
    }
    for j in &listed {
        c.cancel_job(pb::CancelJobRequest { id: j.id.clone() }).await.expect("CancelJob answers");
    }
    let until = Instant::now() + Duration::from_secs(30);
    for j in &listed {
        loop {
            let now = c.get_job(pb::GetJobRequest { id: j.id.clone() }).await.expect("GetJob answers").into_inner();
            let state = pb::JobState::try_from(now.state).unwrap_or_default();
            if matches!(state, pb::JobState::Succeeded | pb::JobState::Failed | pb::JobState::Cancelled) {
                break;
            }
            assert!(Instant::now() < until, "job {} did not end after CancelJob: {now:?}", j.id);
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
}
