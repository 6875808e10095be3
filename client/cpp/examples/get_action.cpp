// An action of the shipped FetchTheKey model for an observation of zeros:
//   get-action HOST:PORT TOKEN_FILE
#include <cstdio>
#include <vector>

#include "prr/client.h"

int main(int argc, char** argv) {
  if (argc != 3) return 64;
  prr::ChannelOptions options;
  options.address = argv[1];
  options.token = prr::read_token(argv[2]);
  prr::Policy policy(options);
  try {
    const std::vector<float> observation(27, 0.0f);
    const prr::v1::GetActionResponse r = policy.get_action("fetch-the-key", "key1", observation);
    std::printf("action %u from version %u\n", r.action().discrete(), r.version());
  } catch (const prr::StatusError& e) {  // e.code(): NOT_FOUND, UNAUTHENTICATED, ...
    std::fprintf(stderr, "%s\n", e.what());
    return 1;
  }
}
