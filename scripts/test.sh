#!/usr/bin/env bash
# `make test`: lint, then the whole test suite. Fails loudly when no test ran.
set -uo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
export PIPELINE_NO_PROGRESS=1
status=0

# Lint (ruff, ruff format, snakefmt) and snakemake --lint run as tests (tests/test_lint.py, tests/test_workflow.py).
echo "== pytest"
report=$(mktemp)
"$VENV/bin/python" -m pytest -q -p no:cacheprovider --timeout=900 --junitxml="$report" "$@"
rc=$?
if [ $rc -eq 5 ]; then
    echo "error: pytest collected no tests" >&2
    exit 1
fi
[ $rc -ne 0 ] && status=1
# A run that executed no test is a failure, whatever pytest's exit code.
ran=$("$VENV/bin/python" - "$report" <<'PY'
import sys, xml.etree.ElementTree as ET
root = ET.parse(sys.argv[1]).getroot()
suites = [root] if root.tag == "testsuite" else list(root)
tests = sum(int(s.get("tests", 0)) for s in suites)
skipped = sum(int(s.get("skipped", 0)) for s in suites)
failed = sum(int(s.get("failures", 0)) + int(s.get("errors", 0)) for s in suites)
print(tests - skipped - failed, failed, skipped)
PY
)
read -r passed failed skipped <<<"$ran"
echo "$passed passed, $failed failed, $skipped skipped"
if [ "${passed:-0}" -eq 0 ]; then
    echo "error: no test passed" >&2
    exit 1
fi
exit $status
