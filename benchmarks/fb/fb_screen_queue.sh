#!/bin/sh
# Run screening arms one after another in this process slot: `sh benchmarks/fb/fb_screen_queue.sh ARM:SEED[:STEPS] ...`
# (each resumes its checkpoint if it has one; a finished run returns at once; STEPS defaults to the screen's 60k).
for item in "$@"; do
  arm=${item%%:*}; rest=${item#*:}; seed=${rest%%:*}
  case "$rest" in *:*) steps="--steps ${rest#*:}" ;; *) steps="" ;; esac
  .venv/bin/python benchmarks/fb/fb_screen.py train "$arm" --seed "$seed" $steps || exit 1
done
