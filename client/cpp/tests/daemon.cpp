#include "daemon.h"

#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <condition_variable>
#include <fstream>
#include <sstream>
#include <stdexcept>

namespace prr::testing {

Daemon::Daemon(std::string binary, const std::filesystem::path& models, const std::filesystem::path& dir,
               std::vector<std::string> extra)
    : binary_(std::move(binary)), dir_(dir), extra_(std::move(extra)) {
  std::filesystem::create_directories(dir_);
  // Jobs write new versions into the models root: each daemon has its own copy.
  std::filesystem::copy(models, dir_ / "models", std::filesystem::copy_options::recursive);
  start("127.0.0.1:0");
}

Daemon::~Daemon() { stop(); }

void Daemon::start(const std::string& listen) {
  std::vector<std::string> args = {binary_, "serve", "--models", (dir_ / "models").string(), "--listen", listen,
                                   "--metrics-listen", "off", "--data-dir", (dir_ / "data").string(),
                                   "--log-format", "json"};
  args.insert(args.end(), extra_.begin(), extra_.end());
  int fds[2];
  if (pipe(fds) != 0) throw std::runtime_error("pipe failed");
  const pid_t pid = fork();
  if (pid < 0) throw std::runtime_error("fork failed");
  if (pid == 0) {
    dup2(fds[1], 1);
    dup2(fds[1], 2);
    close(fds[0]);
    close(fds[1]);
    std::vector<char*> argv;
    for (std::string& a : args) argv.push_back(a.data());
    argv.push_back(nullptr);
    execv(argv[0], argv.data());
    _exit(127);
  }
  close(fds[1]);
  pid_ = pid;
  out_ = fds[0];
  {
    std::lock_guard<std::mutex> lock(mu_);
    log_.clear();
  }
  // The reader keeps the pipe drained for the daemon's whole life.
  std::condition_variable ready;
  std::string found;
  bool ended = false;
  reader_ = std::thread([this, &ready, &found, &ended] {
    std::string line;
    char buf[4096];
    bool told = false;
    for (ssize_t n; (n = read(out_, buf, sizeof buf)) > 0;) {
      std::lock_guard<std::mutex> lock(mu_);
      log_.append(buf, static_cast<size_t>(n));
      for (ssize_t i = 0; i < n; ++i) {
        if (buf[i] != '\n') {
          line.push_back(buf[i]);
          continue;
        }
        const auto at = line.find("\"listen\":\"");
        if (!told && line.find("\"prrd serving\"") != std::string::npos && at != std::string::npos) {
          const auto begin = at + 10;
          found = line.substr(begin, line.find('"', begin) - begin);
          told = true;
          ready.notify_all();
        }
        line.clear();
      }
    }
    std::lock_guard<std::mutex> lock(mu_);
    if (!told) {
      ended = true;
      ready.notify_all();
    }
  });
  std::unique_lock<std::mutex> lock(mu_);
  if (!ready.wait_for(lock, std::chrono::seconds(60), [&] { return !found.empty() || ended; }) || found.empty()) {
    const std::string tail = log_.substr(log_.size() > 4000 ? log_.size() - 4000 : 0);
    lock.unlock();
    stop();
    throw std::runtime_error("prrd did not report its address within 60 s:\n" + tail);
  }
  address_ = found;
}

std::string Daemon::admin_token() const {
  std::ifstream in(dir_ / "data" / "admin.token");
  std::string token;
  in >> token;
  return token;
}

bool Daemon::stop() {
  if (pid_ < 0) return true;
  kill(pid_, SIGTERM);
  int status = 0;
  bool exited = false;
  for (int i = 0; i < 300 && !exited; ++i) {
    exited = waitpid(pid_, &status, WNOHANG) == pid_;
    if (!exited) std::this_thread::sleep_for(std::chrono::milliseconds(100));
  }
  if (!exited) {
    kill(pid_, SIGKILL);
    waitpid(pid_, &status, 0);
  }
  pid_ = -1;
  if (reader_.joinable()) reader_.join();
  close(out_);
  out_ = -1;
  return exited && WIFEXITED(status) && WEXITSTATUS(status) == 0;
}

void Daemon::kill_9() {
  if (pid_ < 0) return;
  kill(pid_, SIGKILL);
  int status = 0;
  waitpid(pid_, &status, 0);
  pid_ = -1;
  if (reader_.joinable()) reader_.join();
  close(out_);
  out_ = -1;
}

void Daemon::restart() {
  stop();
  start(address_);
}

std::string Daemon::log() const {
  std::lock_guard<std::mutex> lock(mu_);
  return log_;
}

}  // namespace prr::testing
