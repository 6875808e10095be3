#!/usr/bin/env bash
# The kill -9 campaign (tests/tests/campaign.rs): a real prrd serve on a temporary models root and
# data folder runs TRANSFER_RESIDUAL and ACQUIRE jobs and is killed with SIGKILL at random
# moments (while a job trains, while a model version is being saved, right after a submission),
# then restarted; after every kill and start it checks that no version is half-written, no save
# of a dead writer is left, no job record is lost, and every job resumes, is held or fails with a
# reason; at the end held jobs are resumed, every job has ended and every succeeded one is served.
# Prints the figures.
# Usage: scripts/kill-campaign.sh [KILLS [SEED]]   (default 20 kills, seed 20; the suite runs 5)
set -euo pipefail
cd "$(dirname "$0")/.."
export PRR_KILLS="${1:-20}" PRR_KILL_SEED="${2:-20}"
exec cargo test -p prr-tests --test main --locked campaign::kill_9_campaign_of_20_kills -- --ignored --nocapture
