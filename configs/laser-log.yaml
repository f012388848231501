# One 2D laser log (CARMEN FLASER / ROBOTLASER1, optionally g2o VERTEX_SE2 poses and
# #LOOP EDGES), split in time: the first `split` of its scans are the reference sequence,
# the rest the working sequence.  The log's (corrected) poses are the ground truth.
#   bmmplace run -c configs/laser-log.yaml \
#       --set dataset.path=../shared/datasets/laser/intel-corrected.log.gz -o runs/intel
dataset:
  kind: laser-log
  path: null          # required: --set dataset.path=LOG (plain or .gz, format detected from content)
  split: 0.5          # fraction of scans in the reference sequence
evaluate:
  radius_m: 3.0       # a reference scan within 3 m of a working scan is a true place
