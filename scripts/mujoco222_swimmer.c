/* The baseline of the SwimmerGather speed benchmark (scripts/swimmer-speed.sh): Debian's MuJoCo
 * 2.2.2 (libmujoco-dev) stepping prr's swimmer MJCF in a plain C loop, as the environment steps
 * it: per environment step, two torques drawn uniformly in [-80, 80] (clamped to the motors'
 * +-50 by MuJoCo), 50 mj_step calls, then mj_forward. No balls, no sensors: the physics alone.
 * Prints env steps per second of this process's CPU time. Usage: mujoco222_swimmer MJCF [STEPS] */
#include <mujoco/mujoco.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

static double cpu_seconds(void) {
  struct timespec t;
  clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &t);
  return t.tv_sec + t.tv_nsec * 1e-9;
}

int main(int argc, char **argv) {
  if (argc < 2) {
    fprintf(stderr, "usage: %s MJCF [STEPS]\n", argv[0]);
    return 2;
  }
  long steps = argc > 2 ? atol(argv[2]) : 40000;
  char error[1000] = "";
  mjModel *m = mj_loadXML(argv[1], NULL, error, sizeof error);
  if (!m) {
    fprintf(stderr, "%s: %s\n", argv[1], error);
    return 1;
  }
  mjData *d = mj_makeData(m);
  unsigned long long state = 1;
  double t0 = cpu_seconds();
  for (long i = 0; i < steps; i++) {
    for (int j = 0; j < m->nu; j++) {
      state = state * 6364136223846793005ULL + 1442695040888963407ULL;
      d->ctrl[j] = -80.0 + 160.0 * (double)(state >> 11) / 9007199254740992.0;
    }
    for (int k = 0; k < 50; k++) mj_step(m, d);
    mj_forward(m, d);
    if ((i + 1) % 5000 == 0) mj_resetData(m, d);
  }
  double cpu = cpu_seconds() - t0;
  printf("mujoco %s plain C loop: %ld env steps (frame skip 50) in %.2f s CPU: %.0f per CPU second\n", mj_versionString(),
         steps, cpu, steps / cpu);
  mj_deleteData(d);
  mj_deleteModel(m);
  return 0;
}
