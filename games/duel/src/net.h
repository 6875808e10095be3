// What the network modes share: the token file and status names.
#pragma once

#include <grpcpp/grpcpp.h>

#include <string>

namespace duel {

// The token in `path`, trimmed; a UsageError naming the file when it is missing or empty.
std::string read_token(const std::string& path);
// The status code's name, e.g. `UNAVAILABLE`.
const char* status_name(grpc::StatusCode code);

}  // namespace duel
