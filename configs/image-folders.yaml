# A reference folder and a working folder of images (files directly inside each folder;
# subfolders are ignored), one camera.  Ground truth, optional: a CSV with columns
# query,matches (matches separated by ';').
#   bmmplace run -c configs/image-folders.yaml \
#       --set dataset.reference=../shared/datasets/images/campus \
#       --set dataset.working=../shared/datasets/images/campus/holdout \
#       --set dataset.ground_truth=../shared/datasets/images/campus/ground_truth.csv -o runs/campus
dataset:
  kind: image-folders
  reference: null     # required: --set dataset.reference=DIR
  working: null       # required: --set dataset.working=DIR
  ground_truth: null  # optional: --set dataset.ground_truth=FILE.csv
extract:
  laser:
    enabled: false
