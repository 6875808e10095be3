#include "cli.h"

#include <cerrno>
#include <cmath>
#include <cstdlib>

#include "prr/client.h"

namespace duel {

std::string token_of(const std::string& path) {
  try {
    return prr::read_token(path);
  } catch (const std::invalid_argument& e) {
    throw UsageError(std::string("--token-file: ") + e.what());
  }
}

Options::Options(int argc, char** argv, int first, const std::set<std::string>& valued,
                 const std::set<std::string>& flags) {
  for (int i = first; i < argc; ++i) {
    const std::string arg = argv[i];
    if (arg.rfind("--", 0) != 0) throw UsageError("unexpected argument `" + arg + "`");
    const std::string name = arg.substr(2);
    if (flags.count(name)) {
      values_[name] = "1";
    } else if (valued.count(name)) {
      if (i + 1 >= argc) throw UsageError("--" + name + " needs a value");
      values_[name] = argv[++i];
    } else {
      throw UsageError("unknown option --" + name);
    }
  }
}

std::string Options::str(const std::string& name, const std::string& fallback) const {
  auto it = values_.find(name);
  return it == values_.end() ? fallback : it->second;
}

std::string Options::required(const std::string& name) const {
  auto it = values_.find(name);
  if (it == values_.end() || it->second.empty()) throw UsageError("--" + name + " is required");
  return it->second;
}

long long Options::integer(const std::string& name, long long fallback, long long lo,
                           long long hi) const {
  auto it = values_.find(name);
  if (it == values_.end()) return fallback;
  char* end = nullptr;
  errno = 0;
  const long long v = std::strtoll(it->second.c_str(), &end, 10);
  if (errno != 0 || end == it->second.c_str() || *end != '\0' || v < lo || v > hi) {
    throw UsageError("--" + name + " must be an integer in [" + std::to_string(lo) + ", " +
                     std::to_string(hi) + "], got `" + it->second + "`");
  }
  return v;
}

double Options::real(const std::string& name, double fallback, double lo, double hi) const {
  auto it = values_.find(name);
  if (it == values_.end()) return fallback;
  char* end = nullptr;
  const double v = std::strtod(it->second.c_str(), &end);
  if (end == it->second.c_str() || *end != '\0' || !std::isfinite(v) || v < lo || v > hi) {
    throw UsageError("--" + name + " must be a number in [" + std::to_string(lo) + ", " +
                     std::to_string(hi) + "], got `" + it->second + "`");
  }
  return v;
}

}  // namespace duel
