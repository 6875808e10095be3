// A real `prrd serve` for the tests: its own data folder and copy of the shipped models, on a
// free loopback port read back from its log; stopped with SIGTERM, restarted on the same port.
#pragma once

#include <sys/types.h>

#include <filesystem>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

namespace prr::testing {

class Daemon {
 public:
  /// Starts `binary serve` on 127.0.0.1:0 with `models` copied into `dir` and `extra` arguments.
  Daemon(std::string binary, const std::filesystem::path& models, const std::filesystem::path& dir,
         std::vector<std::string> extra = {});
  ~Daemon();
  Daemon(const Daemon&) = delete;
  Daemon& operator=(const Daemon&) = delete;

  /// `127.0.0.1:PORT`.
  const std::string& address() const { return address_; }
  /// The admin token the daemon wrote into its data folder.
  std::string admin_token() const;
  /// SIGTERM and the exit status (SIGKILL after 30 s); true when it exited with 0.
  bool stop();
  /// SIGKILL at once (a crash: no drain, connections dropped).
  void kill_9();
  /// Starts it again with the same port, data and models.
  void restart();
  /// Its log so far.
  std::string log() const;

 private:
  void start(const std::string& listen);

  std::string binary_;
  std::filesystem::path dir_;
  std::vector<std::string> extra_;
  std::string address_;
  pid_t pid_ = -1;
  int out_ = -1;
  std::thread reader_;
  mutable std::mutex mu_;
  std::string log_;
};

}  // namespace prr::testing
