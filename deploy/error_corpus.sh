#!/usr/bin/env bash
# The hostile-input corpus against the real Triton and gssc serve side by side (deploy/error_corpus.py;
# needs .venv from `make install-test`): bash deploy/error_corpus.sh [--out DIR] [--timeout-s S] [--random N]
set -euo pipefail
cd "$(dirname "$0")/.." && exec .venv/bin/python deploy/error_corpus.py "$@"
