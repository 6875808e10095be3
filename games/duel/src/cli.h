// The command line of `duel-game`: `--name value` options and `--flag`s after the mode.
#pragma once

#include <map>
#include <set>
#include <stdexcept>
#include <string>

namespace duel {

// A bad command line: the message names the option and the reason (exit code 64).
struct UsageError : std::runtime_error {
  using std::runtime_error::runtime_error;
};

// The token in the --token-file `path` (prr::read_token), a UsageError naming the file otherwise.
std::string token_of(const std::string& path);

class Options {
 public:
  // Parses argv[first..argc); `flags` take no value. Unknown options are UsageErrors.
  Options(int argc, char** argv, int first, const std::set<std::string>& valued,
          const std::set<std::string>& flags);
  bool has(const std::string& name) const { return values_.count(name) > 0; }
  std::string str(const std::string& name, const std::string& fallback) const;
  std::string required(const std::string& name) const;
  long long integer(const std::string& name, long long fallback, long long lo, long long hi) const;
  double real(const std::string& name, double fallback, double lo, double hi) const;

 private:
  std::map<std::string, std::string> values_;
};

}  // namespace duel
