// prr::client against a real prrd (tests/daemon.h starts it with the shipped models): Policy
// calls and their statuses, StreamActions, TLS, `attach` feeding a transfer job on a toy
// environment, before and across a daemon restart, and the examples of docs/cpp-client.md.
// A tiny harness: CHECK counts failures.
//
// usage: prr-client-tests --prrd PRRD --models DIR --work DIR [--tls-cert PEM --tls-key PEM]
//                         [--examples DIR] [NAME...]
#include <google/protobuf/struct.pb.h>
#include <sys/wait.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <functional>
#include <map>
#include <thread>

#include "daemon.h"
#include "prr/attach.h"
#include "prr/client.h"
#include "prr/v1/training.grpc.pb.h"

namespace fs = std::filesystem;
using prr::testing::Daemon;

namespace {

int failures = 0;
#define CHECK(cond)                                                        \
  do {                                                                     \
    if (!(cond)) {                                                         \
      std::printf("%s:%d: CHECK failed: %s\n", __FILE__, __LINE__, #cond); \
      ++failures;                                                          \
    }                                                                      \
  } while (0)

// The status code `call` fails with (OK when it does not fail).
grpc::StatusCode code_of(const std::function<void()>& call, std::string* details = nullptr) {
  try {
    call();
  } catch (const prr::StatusError& e) {
    if (details) *details = e.what();
    return e.code();
  }
  return grpc::StatusCode::OK;
}

bool contains(const std::string& text, const std::string& part) { return text.find(part) != std::string::npos; }

struct Setup {
  std::string prrd;
  fs::path models, work, tls_cert, tls_key, examples;
};

// Runs `command`; its standard output and exit status.
std::pair<std::string, int> run(const std::string& command) {
  std::FILE* p = popen(command.c_str(), "r");
  if (!p) return {"", -1};
  std::string out;
  char buf[4096];
  for (size_t n; (n = std::fread(buf, 1, sizeof buf, p)) > 0;) out.append(buf, n);
  const int status = pclose(p);
  return {out, WIFEXITED(status) ? WEXITSTATUS(status) : -1};
}

constexpr const char* kModel = "fetch-the-key";  // shipped: versions 1 and 2, 27 numbers, 4 actions
constexpr int kObs = 27;
constexpr const char* kPolicyToken = "policy-secret";

fs::path write_file(const fs::path& path, const std::string& text) {
  std::ofstream(path) << text;
  fs::permissions(path, fs::perms::owner_read | fs::perms::owner_write);
  return path;
}

prr::ChannelOptions channel(const Daemon& d, const std::string& token) {
  prr::ChannelOptions o;
  o.address = d.address();
  o.token = token;
  o.call_timeout = std::chrono::seconds(20);
  return o;
}

void test_policy(const Setup& s) {
  const fs::path dir = s.work / "policy";
  fs::create_directories(dir);
  Daemon d(s.prrd, s.models, dir, {"--policy-token-file", write_file(dir / "policy.token", kPolicyToken).string()});
  prr::Policy policy(channel(d, kPolicyToken));

  const std::vector<float> obs(kObs, 0.0f);
  const prr::v1::GetActionResponse a = policy.get_action(kModel, "key1", obs, true);
  CHECK(a.action().kind_case() == prr::v1::Action::kDiscrete && a.action().discrete() < 4);
  CHECK(a.version() == 2 && a.weights_size() == 3);

  prr::v1::GetActionsRequest many;
  many.set_model(kModel);
  many.set_task("key2");
  many.set_include_distribution(true);
  for (int row = 0; row < 3; ++row) many.mutable_observations()->Add(obs.begin(), obs.end());
  const prr::v1::GetActionsResponse m = policy.get_actions(many);
  CHECK(m.actions_size() == 3 && m.log_probs_size() == 3 && m.distributions_size() == 3);
  CHECK(m.distributions(0).categorical().logits_size() == 4);

  // The daemon's statuses, with its messages.
  std::string why;
  CHECK(code_of([&] { policy.get_action("no-such-model", "key1", obs); }, &why) == grpc::StatusCode::NOT_FOUND);
  CHECK(contains(why, "Policy.GetAction: NOT_FOUND") && contains(why, "no-such-model"));
  CHECK(code_of([&] { policy.get_action(kModel, "no-such-task", obs); }) == grpc::StatusCode::NOT_FOUND);
  CHECK(code_of([&] { policy.get_action(kModel, "key1", std::vector<float>(5, 0.0f)); }, &why) ==
        grpc::StatusCode::INVALID_ARGUMENT);
  CHECK(contains(why, "27"));
  prr::Policy wrong(channel(d, "not-the-token"));
  CHECK(code_of([&] { wrong.get_action(kModel, "key1", obs); }) == grpc::StatusCode::UNAUTHENTICATED);
  prr::Policy anonymous(channel(d, ""));
  CHECK(code_of([&] { anonymous.get_actions(many); }) == grpc::StatusCode::UNAUTHENTICATED);
  prr::Policy admin(channel(d, d.admin_token()));
  CHECK(admin.get_action(kModel, "key1", obs).version() == 2);

  // Tokens and addresses a header or a channel cannot carry.
  bool refused = false;
  try {
    prr::Policy spaced(channel(d, "two words"));
  } catch (const std::invalid_argument& e) {
    refused = contains(e.what(), "character 4");
  }
  CHECK(refused);
  refused = false;
  try {
    prr::read_token((dir / "missing.token").string());
  } catch (const std::invalid_argument& e) {
    refused = contains(e.what(), "missing.token: cannot be read");
  }
  CHECK(refused);
  CHECK(prr::read_token(write_file(dir / "padded.token", "\n  abc \n").string()) == "abc");
  // Nothing listens there: UNAVAILABLE within the deadline, no hang.
  prr::ChannelOptions nowhere = channel(d, kPolicyToken);
  nowhere.address = "127.0.0.1:1";
  nowhere.call_timeout = std::chrono::seconds(5);
  CHECK(code_of([&] { prr::Policy(nowhere).get_action(kModel, "key1", obs); }) == grpc::StatusCode::UNAVAILABLE);
}

void test_stream_actions(const Setup& s) {
  const fs::path dir = s.work / "stream";
  fs::create_directories(dir);
  Daemon d(s.prrd, s.models, dir);
  prr::Policy policy(channel(d, d.admin_token()));
  auto stream = policy.stream_actions();
  prr::v1::GetActionRequest request;
  request.set_model(kModel);
  request.set_task("key2");
  request.set_greedy(true);
  for (int k = 0; k < kObs; ++k) request.add_observation(0.0f);
  int answered = 0;
  for (int step = 0; step < 8; ++step) {
    request.set_observation(step % kObs, 1.0f);  // a different observation each step
    CHECK(stream->send(request));
    CHECK(!stream->send(request));  // one request at a time
    prr::v1::GetActionResponse r;
    double latency = -1;
    if (stream->wait(&r, std::chrono::seconds(20), &latency)) {
      ++answered;
      CHECK(r.action().discrete() < 4 && r.version() == 2 && latency >= 0);
    }
    CHECK(!stream->waiting());
  }
  CHECK(answered == 8);
  const grpc::Status done = stream->finish();
  CHECK(done.ok());
  CHECK(stream->ended() && !stream->send(request));

  // A refused request ends its stream with the status.
  auto bad = policy.stream_actions();
  request.set_model("no-such-model");
  CHECK(bad->send(request));
  prr::v1::GetActionResponse r;
  CHECK(!bad->wait(&r, std::chrono::seconds(20)));
  const grpc::Status refused = bad->finish();
  CHECK(refused.error_code() == grpc::StatusCode::NOT_FOUND && contains(refused.error_message(), "no-such-model"));
}

// Two replicas told apart by what they serve: `a` has version 1 of the model only, `b` also
// version 2, so the latest version in an answer names the replica that gave it.
void test_replicas_balance_and_fail_over(const Setup& s) {
  const fs::path dir = s.work / "replicas";
  const fs::path only_v1 = dir / "models-v1";
  fs::create_directories(dir / "a");
  fs::create_directories(dir / "b");
  fs::copy(s.models, only_v1, fs::copy_options::recursive);
  fs::remove_all(only_v1 / kModel / "2");
  Daemon a(s.prrd, only_v1, dir / "a");
  Daemon b(s.prrd, s.models, dir / "b");
  prr::ChannelOptions options;
  options.address = a.address() + ",http://" + b.address();
  prr::Policy policy(options);
  const std::vector<float> obs(kObs, 0.1f);
  std::map<int, int> by_replica;
  for (int i = 0; i < 40; ++i) by_replica[policy.get_action(kModel, "key1", obs).version()]++;
  std::printf("  40 GetAction calls: %d from replica a, %d from replica b\n", by_replica[1], by_replica[2]);
  CHECK(by_replica[1] > 0 && by_replica[2] > 0);

  // A stream, then its replica killed: unary calls and the stream go on on the other one.
  auto stream = policy.stream_actions();
  prr::v1::GetActionRequest request;
  request.set_model(kModel);
  request.set_task("key1");
  for (int k = 0; k < kObs; ++k) request.add_observation(0.1f);
  prr::v1::GetActionResponse r;
  CHECK(stream->send(request) && stream->wait(&r, std::chrono::seconds(20)));
  const int on = static_cast<int>(r.version()), other = on == 1 ? 2 : 1;
  (on == 1 ? a : b).kill_9();
  int failed = 0, from_other = 0;
  for (int i = 0; i < 20; ++i) {
    try {
      from_other += static_cast<int>(policy.get_action(kModel, "key1", obs).version()) == other;
    } catch (const prr::StatusError& e) {
      std::printf("  GetAction after the kill: %s\n", e.what());
      ++failed;
    }
  }
  CHECK(failed == 0 && from_other == 20);
  int answered = 0;
  for (int step = 0; step < 5; ++step) {
    CHECK(stream->send(request));
    if (stream->wait(&r, std::chrono::seconds(20))) answered += static_cast<int>(r.version()) == other;
  }
  std::printf("  stream on replica %s, killed: %d of 5 answered by the other after %d re-open(s)\n",
              on == 1 ? "a" : "b", answered, stream->reopens());
  CHECK(answered == 5 && stream->reopens() >= 1);
  CHECK(stream->finish().ok());

  // Malformed lists are refused before anything is dialled.
  for (const char* bad : {"127.0.0.1:1,,127.0.0.1:2", "127.0.0.1:1,127.0.0.1:1", "127.0.0.1:1,nohost"}) {
    prr::ChannelOptions o;
    o.address = bad;
    bool refused = false;
    try {
      prr::make_channel(o);
    } catch (const std::invalid_argument&) {
      refused = true;
    }
    CHECK(refused);
  }
  CHECK(prr::channel_target("http://127.0.0.1:1, 127.0.0.1:2") == "ipv4:127.0.0.1:1,127.0.0.1:2");
  CHECK(prr::channel_target("dns:///prrd.example:50051") == "dns:///prrd.example:50051");
}

void test_tls(const Setup& s) {
  if (s.tls_cert.empty()) {
    std::printf("  no --tls-cert given: TLS not tested\n");
    ++failures;
    return;
  }
  const fs::path dir = s.work / "tls";
  fs::create_directories(dir);
  Daemon d(s.prrd, s.models, dir, {"--tls-cert", s.tls_cert.string(), "--tls-key", s.tls_key.string()});
  prr::ChannelOptions o = channel(d, d.admin_token());
  o.tls_ca_file = s.tls_cert.string();  // self-signed: the certificate is its own CA
  o.tls_server_name = "localhost";
  const std::vector<float> obs(kObs, 0.0f);
  CHECK(prr::Policy(o).get_action(kModel, "key1", obs).version() == 2);
  o.call_timeout = std::chrono::seconds(5);
  prr::ChannelOptions plain = o;
  plain.tls_ca_file.clear();
  CHECK(code_of([&] { prr::Policy(plain).get_action(kModel, "key1", obs); }) == grpc::StatusCode::UNAVAILABLE);
  prr::ChannelOptions system_roots = plain;
  system_roots.tls = true;
  CHECK(code_of([&] { prr::Policy(system_roots).get_action(kModel, "key1", obs); }) ==
        grpc::StatusCode::UNAVAILABLE);
  prr::ChannelOptions missing = o;
  missing.tls_ca_file = (dir / "missing.pem").string();
  bool refused = false;
  try {
    prr::Policy p(missing);
  } catch (const std::invalid_argument& e) {
    refused = contains(e.what(), "missing.pem: cannot be read");
  }
  CHECK(refused);
}

// A toy game in the model's 27 numbers: the observation is the step within the episode
// (one-hot), the reward 1 for the episode's target action (its id modulo 4) and 0 otherwise.
// Even episodes end in a terminal state after 5 steps, odd ones are cut off (truncated) after 8,
// so that both ends travel. `delay` slows each step down (a game's own work).
class Countdown : public prr::VectorEnv {
 public:
  explicit Countdown(int n) : steps_(static_cast<size_t>(n)), episode_(static_cast<size_t>(n)) {}
  int instances() const override { return static_cast<int>(steps_.size()); }
  int observation_size() const override { return kObs; }
  prr::ActionSpace action_space() const override { return prr::ActionSpace::discrete(4); }
  void reset(std::vector<float>& observations, std::vector<uint64_t>& ids) override {
    ++resets;
    for (size_t i = 0; i < steps_.size(); ++i) {
      start(i);
      observations[i * kObs] = 1.0f;  // step 0; the rest are the library's zeros
      ids[i] = episode_[i];
    }
  }
  void step(const prr::Actions& actions, std::vector<prr::InstanceStep>& out) override {
    for (size_t i = 0; i < steps_.size(); ++i) {
      prr::InstanceStep& s = out[i];
      s.episode_id = episode_[i];
      s.reward = actions.actions[i].discrete == episode_[i] % 4 ? 1.0f : 0.0f;
      ++steps_[i];
      const bool even = episode_[i] % 2 == 0;
      s.terminated = even && steps_[i] == 5;
      s.truncated = !even && steps_[i] == 8;
      if (s.truncated) observe(i, &s.final_observation);
      if (s.terminated) ++terminated;
      if (s.terminated || s.truncated) {
        ++episodes;
        start(i);
      }
      observe(i, &s.observation);
    }
    batches += 1;
    std::this_thread::sleep_for(delay);
  }
  std::atomic<int> resets{0}, batches{0}, episodes{0}, terminated{0};
  std::chrono::milliseconds delay{0};

 private:
  void start(size_t i) {
    steps_[i] = 0;
    episode_[i] = next_episode_++;
  }
  void observe(size_t i, std::vector<float>* o) const {
    o->assign(kObs, 0.0f);
    (*o)[static_cast<size_t>(steps_[i])] = 1.0f;
  }
  std::vector<int> steps_;
  std::vector<uint64_t> episode_;
  uint64_t next_episode_ = 0;
};

std::unique_ptr<prr::v1::Training::Stub> training(const Daemon& d) {
  return prr::v1::Training::NewStub(prr::make_channel(channel(d, "")));
}

// The new job's id.
std::string submit(const Daemon& d, const prr::v1::SubmitJobRequest& r) {
  grpc::ClientContext ctx;
  prr::authorize(&ctx, channel(d, d.admin_token()));
  prr::v1::SubmitJobResponse response;
  const grpc::Status status = training(d)->SubmitJob(&ctx, r, &response);
  if (!status.ok()) throw prr::StatusError("Training.SubmitJob", status);
  return response.id();
}

// A TRANSFER_RESIDUAL job (Algorithm 3) of the shipped model onto remote:NAME, small and quick.
std::string submit_transfer(const Daemon& d, const std::string& name, const std::string& task, uint64_t episodes) {
  prr::v1::SubmitJobRequest r;
  r.set_kind(prr::v1::TRANSFER_RESIDUAL);
  r.set_base_model(kModel);
  r.mutable_environment()->set_id("remote");
  (*r.mutable_environment()->mutable_params())["name"] = name;
  r.set_task(task);
  r.set_episodes(episodes);
  r.set_seed(1);
  auto& hp = *r.mutable_hyperparameters()->mutable_fields();
  hp["num_steps"].set_number_value(32);
  hp["epochs"].set_number_value(2);
  hp["minibatches"].set_number_value(2);
  return submit(d, r);
}

prr::v1::Job job(const Daemon& d, const std::string& id) {
  grpc::ClientContext ctx;
  prr::authorize(&ctx, channel(d, d.admin_token()));
  ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(20));
  prr::v1::GetJobRequest r;
  r.set_id(id);
  prr::v1::Job j;
  const grpc::Status status = training(d)->GetJob(&ctx, r, &j);
  if (!status.ok()) throw prr::StatusError("Training.GetJob", status);
  return j;
}

prr::AttachOptions attach_options(const Daemon& d, const std::string& token) {
  prr::AttachOptions o;
  o.channel = channel(d, token);
  o.client_name = "prr-client-tests";
  o.log = [](const std::string& line) { std::printf("  attach: %s\n", line.c_str()); };
  return o;
}

void test_attach_feeds_a_transfer(const Setup& s) {
  const fs::path dir = s.work / "attach";
  fs::create_directories(dir);
  Daemon d(s.prrd, s.models, dir, {"--max-concurrent-jobs", "1"});
  const std::string id = submit_transfer(d, "countdown", "countdown", 40);

  // Refusals come at once, with the daemon's status.
  Countdown env(4);
  prr::AttachOptions unknown = attach_options(d, d.admin_token());
  unknown.job_id = "999999";
  CHECK(code_of([&] { prr::attach(env, unknown); }) == grpc::StatusCode::NOT_FOUND);
  prr::AttachOptions wrong = attach_options(d, "not-the-token");
  wrong.job_id = id;
  CHECK(code_of([&] { prr::attach(env, wrong); }) == grpc::StatusCode::UNAUTHENTICATED);
  prr::AttachOptions both = attach_options(d, d.admin_token());
  both.job_id = id;
  both.environment = "countdown";
  bool refused = false;
  try {
    prr::attach(env, both);
  } catch (const std::invalid_argument& e) {
    refused = contains(e.what(), "exactly one of job_id and environment");
  }
  CHECK(refused);

  // A game that breaks its contract is told which instance and field, and leaves.
  class Short : public Countdown {
   public:
    Short() : Countdown(2) {}
    void step(const prr::Actions& actions, std::vector<prr::InstanceStep>& out) override {
      Countdown::step(actions, out);
      out[1].observation.resize(3);
    }
  } broken;
  prr::AttachOptions by_id = attach_options(d, d.admin_token());
  by_id.job_id = id;
  std::string told;
  try {
    prr::attach(broken, by_id);
  } catch (const std::invalid_argument& e) {
    told = e.what();
  }
  CHECK(told == "VectorEnv::step: instance 1's observation has 3 numbers, expected 27");
  CHECK(broken.batches == 1);

  prr::AttachOptions o = attach_options(d, d.admin_token());
  o.environment = "countdown";  // by the environment's name
  const prr::AttachReport report = prr::attach(env, o);
  std::printf("  detached: %s; %llu batches, %llu episodes, %.2f s in the environment\n", report.reason.c_str(),
              static_cast<unsigned long long>(report.batches), static_cast<unsigned long long>(report.episodes),
              report.env_seconds);
  CHECK(report.reason == "job " + id + " succeeded");
  CHECK(report.connections == 1 && report.reconnects == 0 && env.resets == 1);
  CHECK(report.batches == static_cast<uint64_t>(env.batches.load()) && report.steps == report.batches * 4);
  CHECK(report.episodes >= 40 && report.policy_version >= 1);
  CHECK(env.terminated > 0 && env.terminated < env.episodes);  // both ends of an episode travelled
  const prr::v1::Job j = job(d, id);
  CHECK(j.state() == prr::v1::SUCCEEDED);
  CHECK(j.result_model() == kModel && j.result_version() == 3 && j.progress().episodes() >= 40);
  // The new task is served at once, from the version the job wrote.
  prr::Policy policy(channel(d, d.admin_token()));
  const prr::v1::GetActionResponse a = policy.get_action(kModel, "countdown", std::vector<float>(kObs, 0.0f));
  CHECK(a.version() == 3 && a.weights_size() == 4);  // the base's 3 modules and the residual
}

void test_attach_survives_a_restart(const Setup& s) {
  const fs::path dir = s.work / "restart";
  fs::create_directories(dir);
  Daemon d(s.prrd, s.models, dir, {"--max-concurrent-jobs", "1", "--job-checkpoint-secs", "1"});
  const std::string id = submit_transfer(d, "countdown-restart", "countdown", 400);
  Countdown env(4);
  env.delay = std::chrono::milliseconds(5);  // about 100 episodes a second: the restart comes mid-job
  prr::AttachOptions o = attach_options(d, d.admin_token());
  o.job_id = id;
  o.max_reconnects = 40;
  prr::AttachReport report;
  std::string error;
  std::thread game([&] {
    try {
      report = prr::attach(env, o);
    } catch (const std::exception& e) {
      error = e.what();
    }
  });
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(120);
  while (env.episodes < 60 && std::chrono::steady_clock::now() < deadline) {
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  CHECK(env.episodes >= 60);
  // Past a checkpoint, so the restarted daemon resumes the job.
  std::this_thread::sleep_for(std::chrono::milliseconds(1500));
  CHECK(d.stop());
  const int before = env.batches;
  d.restart();
  game.join();
  CHECK(error.empty());
  if (!error.empty()) std::printf("  attach failed: %s\n", error.c_str());
  std::printf("  detached: %s; %d connections, %d reconnects, %llu batches (%d before the restart)\n",
              report.reason.c_str(), report.connections, report.reconnects,
              static_cast<unsigned long long>(report.batches), before);
  CHECK(report.reason == "job " + id + " succeeded");
  CHECK(report.connections == 2 && report.reconnects >= 1 && env.resets == 2);
  CHECK(static_cast<int>(report.batches) > before);
  const prr::v1::Job j = job(d, id);
  CHECK(j.state() == prr::v1::SUCCEEDED && j.resumes() >= 1 && j.progress().episodes() >= 400);
}

// The two examples of docs/cpp-client.md, built against the installed package, do what the
// page says.
void test_examples(const Setup& s) {
  if (s.examples.empty()) {
    std::printf("  no --examples given: the examples not run\n");
    ++failures;
    return;
  }
  const fs::path dir = s.work / "examples";
  fs::create_directories(dir);
  // Policy needs a token only when the daemon has a policy token (or the admin one).
  Daemon d(s.prrd, s.models, dir,
           {"--max-concurrent-jobs", "1", "--policy-token-file", write_file(dir / "policy.token", kPolicyToken).string()});
  const std::string token = (dir / "data" / "admin.token").string();
  const auto [action, code] = run((s.examples / "get-action").string() + " " + d.address() + " " + token);
  std::printf("  get-action: %s", action.c_str());
  CHECK(code == 0 && action.rfind("action ", 0) == 0 && contains(action, " from version 2\n"));
  const auto [refused, refused_code] = run((s.examples / "get-action").string() + " " + d.address() + " " +
                                           write_file(dir / "wrong.token", "wrong").string() + " 2>&1");
  CHECK(refused_code == 1 && contains(refused, "Policy.GetAction: UNAUTHENTICATED"));

  prr::v1::SubmitJobRequest r;
  r.set_kind(prr::v1::PPO_SCRATCH);
  r.mutable_environment()->set_id("remote");
  auto& params = *r.mutable_environment()->mutable_params();
  params["name"] = "walk";
  params["observation_size"] = "4";
  params["actions"] = "2";
  r.set_task("walk");
  r.set_episodes(20);
  (*r.mutable_hyperparameters()->mutable_fields())["num_steps"].set_number_value(32);
  const std::string id = submit(d, r);
  const auto [walked, walk_code] = run((s.examples / "attach-walk").string() + " " + d.address() + " " + token);
  std::printf("  attach-walk: %s", walked.c_str());
  CHECK(walk_code == 0 && walked.rfind("job " + id + " succeeded after ", 0) == 0);
  CHECK(job(d, id).state() == prr::v1::SUCCEEDED);
}

}  // namespace

int main(int argc, char** argv) {
  Setup s;
  std::vector<std::string> only;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    const bool valued = a == "--prrd" || a == "--models" || a == "--work" || a == "--tls-cert" || a == "--tls-key" ||
                        a == "--examples";
    if (valued && i + 1 >= argc) {
      std::fprintf(stderr, "%s needs a value\n", a.c_str());
      return 64;
    }
    if (a == "--prrd") s.prrd = argv[++i];
    else if (a == "--models") s.models = argv[++i];
    else if (a == "--work") s.work = argv[++i];
    else if (a == "--tls-cert") s.tls_cert = argv[++i];
    else if (a == "--tls-key") s.tls_key = argv[++i];
    else if (a == "--examples") s.examples = argv[++i];
    else only.push_back(a);
  }
  if (s.prrd.empty() || s.models.empty() || s.work.empty()) {
    std::fprintf(stderr, "usage: prr-client-tests --prrd PRRD --models DIR --work DIR [--tls-cert PEM --tls-key PEM] "
                 "[--examples DIR] [NAME...]\n");
    return 64;
  }
  const std::vector<std::pair<std::string, void (*)(const Setup&)>> tests = {
      {"policy", test_policy},
      {"stream_actions", test_stream_actions},
      {"replicas_balance_and_fail_over", test_replicas_balance_and_fail_over},
      {"tls", test_tls},
      {"attach_feeds_a_transfer", test_attach_feeds_a_transfer},
      {"attach_survives_a_restart", test_attach_survives_a_restart},
      {"examples", test_examples},
  };
  int ran = 0;
  for (const auto& [name, test] : tests) {
    if (!only.empty() && std::find(only.begin(), only.end(), name) == only.end()) continue;
    const int before = failures;
    const auto start = std::chrono::steady_clock::now();
    std::printf("%s\n", name.c_str());
    std::fflush(stdout);
    try {
      test(s);
    } catch (const std::exception& e) {
      std::printf("  %s threw: %s\n", name.c_str(), e.what());
      ++failures;
    }
    const double took = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
    std::printf("  %s (%.1f s)\n", failures == before ? "ok" : "FAILED", took);
    std::fflush(stdout);
    ++ran;
  }
  if (ran == 0) {
    std::printf("no test is named so\n");
    return 64;
  }
  if (failures > 0) {
    std::printf("%d checks failed\n", failures);
    return 1;
  }
  std::printf("all %d prr::client tests passed\n", ran);
  return 0;
}
