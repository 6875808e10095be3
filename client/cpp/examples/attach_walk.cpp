// A game of N random walks feeding the job that waits for `remote:walk` (4 numbers, 2 actions):
//   attach-walk HOST:PORT TOKEN_FILE
#include <cstdio>

#include "prr/attach.h"

struct Walks : prr::VectorEnv {
  std::vector<float> x = std::vector<float>(8, 0.0f);
  int instances() const override { return 8; }
  int observation_size() const override { return 4; }
  prr::ActionSpace action_space() const override { return prr::ActionSpace::discrete(2); }
  void reset(std::vector<float>& obs, std::vector<uint64_t>&) override {
    for (int i = 0; i < 8; ++i) x[i] = obs[i * 4] = 0.0f;
  }
  void step(const prr::Actions& a, std::vector<prr::InstanceStep>& out) override {
    for (int i = 0; i < 8; ++i) {
      x[i] += a.actions[i].discrete == 1 ? 0.1f : -0.1f;
      out[i].terminated = x[i] > 1.0f || x[i] < -1.0f;
      out[i].reward = x[i] > 1.0f ? 1.0f : 0.0f;
      if (out[i].terminated) x[i] = 0.0f;
      out[i].observation = {x[i], 0.0f, 0.0f, 0.0f};
    }
  }
};

int main(int argc, char** argv) {
  if (argc != 3) return 64;
  prr::AttachOptions options;
  options.channel.address = argv[1];
  options.channel.token = prr::read_token(argv[2]);
  options.environment = "walk";
  Walks game;
  const prr::AttachReport report = prr::attach(game, options);  // until the job ends
  std::printf("%s after %llu steps\n", report.reason.c_str(), static_cast<unsigned long long>(report.steps));
}
