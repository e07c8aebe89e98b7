#!/bin/sh
# Run screening arms one after another in this process slot: `sh benchmarks/fb_screen_queue.sh ARM:SEED ...`
# (each resumes its checkpoint if it has one; a finished run returns at once).
for item in "$@"; do
  arm=${item%:*}; seed=${item#*:}
  .venv/bin/python benchmarks/fb_screen.py train "$arm" --seed "$seed" || exit 1
done
