# The preamble every experiment script sources: strict mode, no file-pattern expansion (the scripts split
# their settings into words, and a setting such as `sim-cem:tracking,clearance_weight=2` must stay one word),
# the repository root as the working directory wherever the script is called from, and the project's
# interpreter (override with PY=...).
set -euo pipefail
set -f
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
PY=${PY:-.venv/bin/python}
