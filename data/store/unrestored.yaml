# Stages whose outputs dvc.lock records but no store holds: they were made on 2026-12-15 (Intel Xeon),
# before the store existed, and that machine's DVC cache is gone. Each entry goes once its stage is re-run
# and stored (`python -m cfb_lib.store verify` fails on an entry whose outputs are all stored).
# (none at present: every output of the committed run is stored)
