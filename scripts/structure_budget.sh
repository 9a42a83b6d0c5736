#!/usr/bin/env bash
# The structure budget (issue 38): no tracked .rs file over 900 lines, and llarva-cli/src
# under 2 000 lines in all. Prints the five largest tracked .rs files and the CLI's total;
# exits 1, naming each offender, when the tree breaks the budget. Needs only git and coreutils.
set -euo pipefail
cd "$(dirname "$0")/.."

max_file=900
max_cli=2000

# Line counts of every tracked .rs file, largest first: "<lines> <path>".
counts=$(git ls-files -z -- '*.rs' | xargs -0 -r wc -l | grep -v ' total$' | sort -rn)
if [ -z "$counts" ]; then
  echo "structure budget: no tracked .rs files" >&2
  exit 1
fi

echo "the five largest tracked .rs files (lines):"
printf '%s\n' "$counts" | head -n 5 | awk '{printf "  %6d  %s\n", $1, $2}'

cli=$(git ls-files -z -- 'llarva-cli/src/*.rs' | xargs -0 -r cat | wc -l)
echo "llarva-cli/src: $cli lines in all (budget $max_cli)"

failed=0
while read -r lines path; do
  if [ "$lines" -gt "$max_file" ]; then
    echo "structure budget: $path has $lines lines (more than $max_file)" >&2
    failed=1
  fi
done <<<"$counts"
if [ "$cli" -gt "$max_cli" ]; then
  echo "structure budget: llarva-cli/src has $cli lines in all (more than $max_cli)" >&2
  failed=1
fi
exit "$failed"
