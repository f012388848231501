# bmmplace configuration: every key with its default.  A config file names only what it
# changes; an unknown key is an error.  Any key can be overridden on the command line with
# --set DOTTED.KEY=VALUE (the value is read as a YAML scalar or list).
# `bmmplace config show -c FILE` prints the effective configuration.

seed: 0                       # seeds every random choice (Algorithm 1 noise, PCA, EM starts)

dataset:
  kind: laser-log             # laser-log | image-folders | sequences (see the README's layouts)
  path: null                  # laser-log: the CARMEN FLASER / ROBOTLASER1 / g2o log, plain or .gz
  split: 0.5                  # laser-log: fraction of scans, in file order, forming the reference
  stride: 1                   # keep every n-th view of the input (1 = all)
  max_views: null             # keep only the first n views of the input, before the split (null = all)
  reference: null             # image-folders / sequences: folder of the reference sequence
  working: null               # image-folders / sequences: folder of the working sequence
  ground_truth: null          # optional CSV with columns query,matches (matches separated by ';')
  on_bad_input: fail          # fail | skip: stop at an unreadable frame / malformed line, or skip and count it

extract:
  chunk_size: 500             # views per checkpointed chunk of a long extraction
  vision:
    enabled: true             # extract SIFT from the cameras, when the dataset has any
    n_features: 200           # SIFT keypoints kept per image (the paper uses 50-200)
    resize_max_side: null     # shrink images so the longer side is at most this (pixels; null = as is)
    contrast_threshold: 0.04  # OpenCV SIFT contrastThreshold: lower finds more, weaker keypoints
    edge_threshold: 10.0      # OpenCV SIFT edgeThreshold: larger keeps more edge-like keypoints
    sigma: 1.6                # OpenCV SIFT sigma of the first octave's Gaussian
  laser:
    enabled: true             # extract laser features, when the dataset has a laser

binarise:
  vision:
    match_distance: 250.0     # Algorithm 1: a descriptor matches an entry within this L2 distance
    ratio: 0.8                # Lowe's ratio test: nearest / second-nearest distance must be below this
    min_views: 1              # drop entries seen in fewer reference views than this
    max_view_fraction: 1.0    # drop entries seen in more than this fraction of reference views (stop words)
    pca_dim: null             # project descriptors to this many PCA dimensions fitted on the reference (null = off)
  laser: {}

fim:
  blocks: null                # FIM row blocks to use, e.g. [laser/lines, camera1/sift] (null = all)
  drop_constant: true         # drop feature rows constant over the reference views (e.g. Table II row 6)

model:
  method: em                  # em (eqs. 1-3, MAP with a Beta prior) | vb (variational Bayes)
  n_components: views         # an integer, views (one component per reference view) or bic (search bic_range)
  bic_range: [2, 64]          # bic: smallest and largest number of components tried
  max_iter: 100               # EM / VB iterations at most
  tol: 0.0001                 # stop when the lower bound changes by less than this (per view)
  n_init: 1                   # random starts; the best lower bound is kept
  init: auto                  # auto | views | kmeans++ | random (auto = views when M = number of views)
  beta_prior: [1.01, 1.01]    # Beta(a, b) smoothing of Theta in the M-step, keeps Theta off 0 and 1

match:
  prior: uniform              # uniform | sequence | file: the prior P(V=i) of eq. 4
  prior_file: null            # prior: file -> CSV of one weight per reference place, in place order

evaluate:
  radius_m: 3.0               # a reference view within this distance of a working view is a true place
  heading_deg: null           # also require headings within this many degrees (cameras; null = ignore)
  truth: auto                 # auto | poses | loops | csv: where ground truth comes from (auto = csv, else poses, else loops)
  add_loops: false            # poses: also count reference views joined by a g2o loop edge as true places
  recall_ks: [1, 5, 10]       # recall@k is reported for these k (1, 5 and 10 always)
  use_p_new: true             # multiply each query's confidence by (1 - p_new) when the match gives p_new
