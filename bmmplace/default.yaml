# bmmplace configuration: every key with its default.  A config file names only what it
# changes; an unknown key is an error.  Any key can be overridden on the command line with
# --set DOTTED.KEY=VALUE (the value is read as a YAML scalar or list).
# `bmmplace config show -c FILE` prints the effective configuration.

seed: 0                       # seeds every random choice (Algorithm 1 noise, PCA, EM starts)

dataset:
  kind: laser-log             # laser-log | image-folders | sequences | rosbag (see the README's layouts)
  path: null                  # laser-log: the CARMEN FLASER / ROBOTLASER1 / g2o log, plain or .gz; rosbag: one bag to split
  split: 0.5                  # laser-log / rosbag path: fraction of scans (views), in time order, forming the reference
  split_end: null             # laser-log / rosbag path: the working sequence ends at this fraction of the views (null = the end); with a map, split 0 makes the whole log the working sequence, and map build takes split 1 as all of it
  stride: 1                   # keep every n-th view of the input (1 = all)
  max_views: null             # keep only the first n views of the input, before the split (null = all)
  reference: null             # image-folders / sequences: folder of the reference sequence; rosbag: its bag
  working: null               # image-folders / sequences: folder of the working sequence; rosbag: its bag
  ground_truth: null          # optional CSV with columns query,matches (matches separated by ';')
  on_bad_input: fail          # fail | skip: stop at an unreadable frame / malformed line, or skip and count it
  ordered: false              # image-folders: the files sort in capture order (time-ordered: match.prior auto uses the sequence prior, SeqSLAM runs)
  sync_tolerance_s: 0.1       # sequences / rosbag: a view takes the image / scan nearest to it in time only within this many seconds, else none from that sensor (null = no limit)
  rosbag:
    laser_topic: null         # sensor_msgs/LaserScan topic (null = the bag's only one; none is fine)
    camera_topics: null       # list of sensor_msgs/Image or CompressedImage topics, each its own camera (null = every image topic)
    pose_topic: null          # nav_msgs/Odometry, geometry_msgs/PoseStamped or PoseWithCovarianceStamped topic, or tf (null = the only one, else tf)
    tf_frames: [map, base_link]  # pose_topic tf: the pose is that of the second frame in the first
    view_every_m: null        # one view every this many metres travelled (null = one per pose message)
    view_every_s: null        # one view every this many seconds (null = one per pose message)

extract:
  chunk_size: 500             # views per checkpointed chunk of a long extraction
  vision:
    enabled: true             # extract SIFT from the cameras, when the dataset has any
    n_features: 200           # SIFT keypoints kept per image (the paper uses 50-200)
    resize_max_side: null     # shrink images so the longer side is at most this (pixels; null = as is)
    upsample_below: 320       # double images whose longer side is below this before SIFT (Lowe 2004: the smallest scales need the pixels; 64x32 frames: 12 -> 21 keypoints; null = never)
    contrast_threshold: 0.04  # OpenCV SIFT contrastThreshold: lower finds more, weaker keypoints
    edge_threshold: 10.0      # OpenCV SIFT edgeThreshold: larger keeps more edge-like keypoints
    sigma: 1.6                # OpenCV SIFT sigma of the first octave's Gaussian
    whole_image:
      enabled: true                 # also describe each whole frame (HOG of a thumbnail): the camera speaks where keypoints fail
      width: 64                     # thumbnail width (pixels) every frame is shrunk (or stretched) to, whatever its size
      height: 48                    # thumbnail height (pixels)
      cell: 8                       # HOG cell side (pixels): 8 gives 8 x 6 cells, 7 x 5 blocks of 36 values
  laser:
    enabled: true             # extract laser features, when the dataset has a laser
    render:
      headings_deg: []              # rendered reference views: for each reference scan, one view rendered from the reference scans around it at its heading plus each of these offsets (deg), a reference place of its own (a revisit from the other way sees what the reference scan had behind it; e.g. [180.0]; empty = none)
      radius_m: 10.0                # rendered views: the reference scans within this distance (m) by pose take part
      join_m: 0.3                   # rendered views: consecutive returns closer than this (m) ... are one wall
      join_share: 0.05              # ... plus this share of their range (a farther step is a depth jump)
    flaser_max_range: 81.0    # reader: a FLASER reading at or beyond this (m) is a no-return (Intel writes 81.83)
    segment_max_points: 6     # Sec. III-A: incremental short segments hold 2 to this many points
    segment_max_residual: 0.05  # a segment stops growing when a point lies farther than this (m) from its TLS line
    segment_max_gap: 1.0      # consecutive points farther apart than this (m) never share a segment
    fuse_angle_deg: 10.0      # fuse a short segment into a line only if their directions differ by at most this
    fuse_offset: 0.15         # ... and both its end points lie within this (m) of the line
    fuse_gap: 1.0             # ... and it starts within this (m) of the line's last point
    fuse_rms: 0.05            # ... and the fused line's RMS residual stays within this (m)
    line_min_length: 2.0      # Table I: a long line is at least this long (m)
    boundary_cap: 20.0        # Table II: readings are clipped to this range (m) before the boundary polygon
    boundary_no_return: cap   # cap | drop: a no-return is a boundary point at boundary_cap, or is left out
    hu_jump: 0.3              # Sec. III-C: a contour piece breaks where consecutive ranges differ by more (m)
    hu_min_points: 5          # contour pieces with fewer returns are dropped
    hist_bins: 40             # laser/ranges: bins of the range histogram
    hist_max_range: 20.0      # laser/ranges: the bins cover [0, this) m; farther returns count in no bin
    polar_sectors: 12         # laser/polar: bearing sectors over the field of view (15 deg for 180 deg)
    polar_ring_edges: [0.0, 1.0, 2.0, 4.0, 8.0, 16.0]  # laser/polar: ring starts (m); the last ring is open and holds no-returns
    d2_bins: 80               # laser/d2: bins of the D2 shape distribution (distances between pairs of end points; 80 bins of 0.25 m against 40 of 0.5 m: recall@1 up on 8 of the 10 shared logs, e.g. killian 0.429 -> 0.453)
    d2_max_range: 20.0        # laser/d2: returns within this range (m) take part; the bins cover [0, this) m
    d2_step: 1                # laser/d2: every n-th valid return is an end point (pairs grow as 1/n^2; 1 = every return)
    pair_angle_bins: 6        # laser/pairs: bins of the angle (0-90 deg) between a pair of D2's end points and the wall's tangent at each end, times d2_bins distance bins (0 = no pair histogram: then binarise.laser.pairs.enabled false)
    pair_tangent_gap: 0.5     # laser/pairs: an end point's tangent joins its two neighbouring end points when both lie this close (m)
    shape_max_range: 20.0     # laser/shape: returns within this range (m) make the contour
    shape_gap: 0.6            # laser/shape: the contour breaks where consecutive returns lie farther apart (m)
    shape_step: 0.1           # laser/shape: the contour is resampled every this many metres
    shape_spacing: 0.5        # laser/shape: one key point (descriptor) every this many metres of contour
    shape_normal_radius: 0.3  # laser/shape: the wall's direction at a key point joins the contour this far (m) either side
    shape_radii: [0.25, 0.55, 1.05, 1.65, 2.45]  # laser/shape: outer radii (m) of the rings of the polar grid around a key point; a sample is split between the two rings whose mid-radii it lies between, and the last radius is a hard cut (between multiples of shape_step, where a straight wall's samples lie)
    shape_sectors: 12         # laser/shape: sectors of angle from the wall's normal

binarise:
  vision:
    enabled: true             # emit the <camera>/sift blocks (Algorithm 1 on the SIFT descriptors)
    match_distance: 250.0     # Algorithm 1: a descriptor matches an entry within this L2 distance
    ratio: 0.9                # Lowe's ratio test: nearest / second-nearest distance must be below this (0.9: near-duplicate entries of one feature silence fewer matches; gardenspoint 0.725 -> 0.740, campus 0.8 -> 1.0, nordland-a 0.542 -> 0.540)
    ratio_distinct: false     # working views: the ratio test's second entry must be another feature; when the two nearest entries lie within match_distance of each other (one feature recorded twice) the nearest matches (off: campus 1.0 -> 0.6, gardenspoint 0.740 -> 0.725, nordland-a 0.558 -> 0.554 with it on)
    min_views: 1              # drop entries seen in fewer reference views than this
    max_view_fraction: 1.0    # drop entries seen in more than this fraction of reference views (stop words)
    pca_dim: null             # project descriptors to this many PCA dimensions fitted on the reference (null = off)
    block_size: 4096          # descriptors resolved together per block of the database build (speed and memory only)
    noise: 0.0                # Algorithm 1's relative perturbation of indexed entries during the build (paper: < 0.005; 0 = off)
    index: auto               # exact | flann | auto: search of earlier entries (auto = flann from auto_threshold descriptors of dim > 16)
    auto_threshold: 200000    # auto uses flann from this many reference descriptors (below it exact is as fast; bench_vision.py)
    flann_trees: 4            # flann: randomized KD-trees per index level (OpenCV FLANN)
    flann_checks: 64          # flann: leaves visited per query and level (32: entries -1.1 % vs exact at 300k; 64: -0.5 %)
    index_buffer: 16384       # flann: newest entries searched by brute force before they become an index level
    whole_image:
      enabled: true                 # emit the <camera>/whole block from the extracted HOG descriptors
      levels: 6                     # uniform thermometer bits per HOG value (Hamming = L1 distance in steps)
      z_max: 1.5                    # the thresholds span [-z_max, z_max] reference standard deviations
  laser:
    lines:
      enabled: true                 # laser/lines: emit the block (Table I)
      distance_bounds: [2.0, 4.0]   # Table I: line distance classes under 2 m, 2-4 m, 4+ m
      counts: [1, 2, 3]             # Table I: one bit per class for at least this many lines
    boundary:
      enabled: true                 # laser/boundary: emit the block (Table II)
      area: [2.0, 4.0, 8.0]         # Table II rows 0-2: area at least this (m2)
      max_dim: [4.0, 8.0, 16.0]     # Table II rows 3-5: MaxDim at least this (m)
      ratio: [1.0, 4.0, 8.0]        # Table II rows 6-8: MaxDim/MinDim at least this (row 6 is always true)
    ranges:
      enabled: true                 # laser/ranges: emit the block (range histogram bits)
      soft: true                    # laser/ranges: bits from the soft histogram (each return split between the two nearest bin centres); false = hard bins
      shares: [0.005, 0.01, 0.02, 0.04, 0.08, 0.16]  # laser/ranges: thermometer bits, a bin holds at least this share of returns (a geometric ladder)
      scales: [1, 4]                # laser/ranges: bits for bins of k merged neighbours, one entry per k ([1, 4]: 0.5 m and 2 m bins)
    d2:
      enabled: true                 # laser/d2: emit the block (heading-invariant shape of the room)
      levels: 32                    # laser/d2: uniform thermometer bits per bin (Hamming = L1 distance in steps of top/levels)
      top: 0.1                      # laser/d2: the highest threshold, a share of the end-point pairs (near the 99th percentile of a 0.25 m bin on the shared logs; 64 levels instead of 32 lost on 7 of the 10)
      scales: [1]                   # laser/d2: bits for bins of k merged neighbours (thresholds times k)
    pairs:
      enabled: true                 # laser/pairs: emit the block (pair distances by their angle to the walls, heading-invariant)
      levels: 32                    # laser/pairs: uniform thermometer bits per cell (Hamming = L1 distance in steps of top/levels)
      top: 0.02                     # laser/pairs: the highest threshold, a share of the pairs' ends (near the 99th percentile of a cell)
    polar:
      enabled: false                # laser/polar: emit the block (heading-bound bits; lowered the fused recall@1 on intel, aces, killian)
      min_share: [0.05, 0.1, 0.2, 0.4]  # laser/polar: one bit per share, set when this share of the sector's beams end in the cell
      dilate: 1                     # laser/polar: a bit is set if the cell or one of this many angular neighbours is occupied
    hu:
      enabled: true                 # laser/hu: emit the block (Algorithm 1 on the contour pieces' Hu vectors)
      match_distance: 0.5           # log-Hu vectors (first `invariants` of them) within this L2 distance match one entry
      ratio: 1.0                    # ratio test on nearest / second-nearest distance (1.0 = off: pieces repeat, e.g. straight walls)
      min_views: 1                  # drop entries seen in fewer reference views than this
      max_view_fraction: 0.25       # drop entries seen in more than this fraction of reference views (straight-wall stop words)
      invariants: 4                 # use Hu's first k invariants (h5-h7 are near 0 and flip sign on near-symmetric pieces)
    shape:
      enabled: true                 # laser/shape: emit the block (bag of words of the contour's local shape contexts)
      words: 1000                   # laser/shape: words per vocabulary (k-means on the reference's shape contexts)
      vocabularies: 4               # laser/shape: independent vocabularies (own k-means++ seeding), one bit per vocabulary and word (1 vocabulary of 500 words instead of 4 of 1000, hard cells: shape bits alone by cosine on 5 logs 0.24-0.46 against 0.32-0.64)
      fit_max_descriptors: 50000    # laser/shape: k-means runs on at most this many reference descriptors (a seeded sample)

fim:
  blocks: null                # FIM row blocks to use, e.g. [laser/lines, camera1/sift] (null = all)
  drop_constant: true         # drop feature rows constant over the reference views (e.g. Table II row 6)

model:
  method: em                  # em (eqs. 1-3, MAP with a Beta prior) | vb (variational Bayes)
  n_components: views         # an integer, views (one component per reference view) or bic (search bic_range)
  bic_range: [2, 64]          # bic: smallest and largest number of components tried
  max_iter: 100               # EM / VB iterations at most
  tol: 0.001                  # stop when the lower bound changes by less than this (per view); 1e-3 against 1e-4: train-em on fhw 53 -> 32 EM iterations, aces 73 -> 35, recall@1 of every laser log's single view alike and fhw's sequence prior 0.692 -> 0.688 (one full results run of all 13 sets at each)
  n_init: 1                   # random starts; the best lower bound is kept
  init: auto                  # auto | views | kmeans++ | random (auto = views when M = number of views)
  beta_prior: [1.01, 1.01]    # em: Beta(a, b) smoothing of Theta in the M-step (MAP), keeps Theta off 0 and 1
  vb_beta_prior: [0.01, 0.01] # vb: Beta(a, b) prior on Theta; sparse, or the ELBO merges all views into one component ([1, 1]: intel M 455 -> 1)
  mean_prior_strength: 0.0    # extra pseudo-views drawn from the mean view: prior Beta(a + s*mean, b + s*(1-mean))
  noise: estimated            # estimated | fixed | none: detector channel per block, P(x=1|theta) = fp + theta*(1-fp-fn)
  false_positive: 0.5         # channel p(seen | absent); estimated: an upper bound on the share of unset bits set noise_lag views later
  false_negative: 0.8         # fixed: channel p(missed | present); estimated: 1 - share of bits seen again noise_lag views later
  noise_lag: 3                # estimated: the rates come from reference views this many apart in the sequence, as a working view is a few metres and a day from its place's reference view (against 1, the next view: with the sequence prior freiburg-101 0.750 -> 0.850, nordland-a 0.758 -> 0.782, belgioioso 0.469 -> 0.490, killian 0.694 -> 0.704; single view within a query or two; 5 lost gardenspoint-day 0.765 -> 0.745)
  noise_per_bit: [laser/shape]  # blocks (names or fnmatch patterns, e.g. 'camera*/sift') whose false-positive rate is per bit: the block's rate times the bit's share of reference views over the block's mean, so a common word shared with a place counts for little and a rare one for much, as inverse document frequency ([] = one rate per block: fusion below cosine NN on aces 0.653 / 0.680 and killian 0.522 / 0.524, laser/shape alone fhw 0.363 -> 0.447, intel 0.366 -> 0.403, killian 0.411 -> 0.444; camera*/sift too: campus 1.000 -> 0.800)
  weighting: learnt           # none | per-bit | learnt: block weights on the log-likelihood (learnt: best or tied on intel, aces, killian, campus, sample)
  learn_window: 2             # learnt: a reference view's true places are those within this many views of it (when the reference has no poses; else evaluate.radius_m)
  learn_max_views: 400        # learnt: reference views sampled for the leave-one-out weight search
  learn_pairs: apart          # learnt: neighbours = a reference view is matched against every other one; apart = only against the views more than learn_window views away in the sequence, its true places those within the radius by pose (a working view is never the scan taken a moment after; without poses, or with fewer than 10 such views, neighbours; apart against neighbours: mixture below cosine NN on 3 sets instead of 6, e.g. aces 0.600 -> 0.640, killian 0.502 -> 0.511); revisits = only against views of another pass (by pose: the robot left the radius and came back), as a working view is; both = each pseudo-query once each way; auto = revisits from 30 revisited views on, else neighbours (revisits: orebro 0.425 -> 0.475, infinite-corridor 0.405 -> 0.437, but lower on 5 of the 10 logs)
  temperature: none           # learnt | none: divide eq. 4's place scores by a temperature fitted on the reference (leave-one-out log loss of the best match); with weighting learnt it comes out near 1 (intel 0.94, killian 1.02, campus 1.06), with weighting none 3-4 and far better calibrated
  weight_concentration: null  # vb: Dirichlet prior on alpha (null = 1/M); small values prune components
  prune_threshold: 0.01       # vb: drop components explaining fewer expected views than this
  resp_truncate: 1.0e-07      # responsibilities below this are left out of the M-step sums (sparse X.T @ Z)
  precision: auto             # auto | float32 | float64 (auto: float64 while features x components <= 4e6; with a sparse Theta, which is float64, the E-step's gather in float32)
  threads: 0                  # threads for the sparse products (0 = all cores)
  storage: auto               # auto | dense | sparse: Theta as features x components, or as stored entries plus one background value per component and block (time and memory linear in the nonzeros; exact for method em with mean_prior_strength 0; auto: sparse there when features x components > 25 million)
  e_step: auto                # auto | exact | truncated: with a sparse Theta, the E-step over every (view, component) pair that shares a stored bit (quadratic in the views for a fixed vocabulary), or truncated to model.candidates components per view found by an inverted index capped at model.postings components per feature (linear; auto: truncated from 20,000 components on)
  candidates: 32              # truncated E-step: candidate components searched per view (plus its start component)
  postings: 64                # truncated E-step: components kept per feature in the capped inverted index (32 found the best component of 87 % of re-observed views at 128,000 route views, 64 of 98 %)

match:
  prior: auto                 # auto | uniform | sequence | file: the prior P(V=i) of eq. 4 (auto = sequence on time-ordered data: laser logs, sequences, image folders with dataset.ordered; else uniform)
  prior_file: null            # prior: file -> CSV of one weight per reference place, in place order
  adapt_weights: true         # time-ordered working views, prior uniform or file: refine the learnt block weights on the working log itself, without labels, so that consecutive working views fall on places the sequence prior links (window and sequence_radius_m); single view up on 6 of the 12 time-ordered sets, down on none (under the sequence prior it lost on 3 of them, so that prior keeps the learnt weights)
  adapt_strength: 0.3         # adapt_weights: penalty on the squared change of each log weight from the learnt one (0.1 won more on orebro and killian but lost on edmonton, belgioioso, fhw; 1.0 lost on freiburg-101, orebro)
  sequence_window: 2          # prior: sequence -> the filter moves the belief up to this many places either way
  sequence_radius_m: 2.0      # prior: sequence -> ... and to every reference place within this many metres of it, by the reference poses, so a place the reference passes twice is one state of the chain (laser logs: 8 of 10 up, e.g. freiburg-101 0.700 -> 0.900, fhw 0.350 -> 0.401, none down; null or no poses = along the sequence only)
  sequence_motion: auto       # prior: sequence -> window = the belief spreads up to sequence_window places either way (and over sequence_radius_m); directed = the state is the place and the direction the working views run along the reference, moving 0 to sequence_window places that way (a route seen again in either direction); auto = directed when the reference has no poses, else window (images: gardenspoint-day 0.855 -> 0.900, nordland-a 0.706 -> 0.758; on the laser logs' maps, with the radius links, mixed)
  sequence_turn: 0.05         # prior: sequence, directed -> share of the belief that turns round at each view (0.01-0.05 alike)
  sequence_learn_iter: 10     # prior: sequence, directed, smoothing -> Baum-Welch passes re-estimating the chain's shares of a move of 0 to sequence_window places and of sequence_turn on the working views themselves, as the two logs' speeds and frame rates fix them (nordland-a 0.782 -> 0.942, gardenspoint-day 0.900 alike; 0 = the uniform moves; on the laser logs' maps the learnt window lost, so it is the directed chain's only)
  sequence_window_max: 8      # prior: sequence_learn_iter -> the directed chain also tries the windows 3, 4, 6, 8, ... above sequence_window up to this and keeps the one whose learnt chain explains the working views best (BIC), so a working log at another frame rate than the reference is followed (every third nordland-a frame: 0.05 -> 1.00; narrower windows lost on short logs; 0 = sequence_window only)
  sequence_learn_max_views: 2000  # prior: sequence_learn_iter -> learn the moves and window on at most this many consecutive working views from the middle of the log, then apply them to every view (the search costs some 10-30 passes of the chain; scripts/bench_sequence.py; 0 = every view)
  sequence_learn_strength: 0.1  # prior: sequence_learn_iter -> Dirichlet prior of this many pseudo-transitions per working view at the uniform moves and sequence_turn, so a short or ambiguous log stays near them (0 = Baum-Welch as is)
  sequence_floor: 0.01        # prior: sequence -> share of the prior spread uniformly, to recover when lost
  sequence_smoothing: true    # prior: sequence -> forward-backward: each view's posterior given the whole working sequence (batch runs; false = the forward filter, given the views so far, as online)
  sequence_outlier: auto      # prior: sequence -> a view's place evidence is (1 - this) x its single-view posterior + this, so one misleading view moves the belief by at most log(1/this) (0 = eq. 4's likelihood as is); auto = 0.1 on the directed chain, whose learnt moves hold the belief on the route (gardenspoint-day 0.900 -> 0.940, nordland-a 0.942 -> 1.000), and 0.01 on the window chain over a map (laser logs: 0.05 lost aces 0.693 -> 0.480); 0 on the directed chain under contrast evidence, which bounds each view's pull by itself
  sequence_evidence: contrast # prior: sequence -> what a view tells the chain: contrast = its scores in units of their own standard deviation over the places, times sequence_contrast (SeqSLAM's local contrast: every view speaks alike, however many bits it has); posterior = its single-view posterior, with the outlier share
  sequence_contrast: auto     # prior: sequence_evidence contrast -> nats per standard deviation of a view's scores; auto = 0.3 on the directed chain (a route: gardenspoint-day 0.945 -> 0.980, its copies at night / 640x360 / 160x120 0.910 / 0.860 / 0.910 -> 0.975 / 0.955 / 0.970, nordland-a 1.000 alike; 0.1 lost nordland-a's exact frames, 0.03 its route) and 12 on the window chain (a map: laser logs fhw 0.688 -> 0.738, belgioioso 0.980 -> 1.000, intel 0.772 -> 0.777, killian 0.712 -> 0.714, the other six alike; 10 and 15 each lost a query somewhere, 0.3 lost five of six)
  confidence_radius_m: 3.0    # a match's confidence: the posterior mass of the reference places within this many metres of the best one, by the reference poses — the probability that the working view was taken near the reported place (AUC-PR on the laser logs, e.g. aces 0.381 -> 0.458, killian 0.291 -> 0.309); null or no poses = the best place's own posterior
  new_place_prior: 0.1        # prior probability that a working view is a new place (background hypothesis of p_new)
  verify:
    enabled: true             # true | false | auto: with laser scans on both sides, align each working view's scan (single view) or local submap (sequence prior) to the reference submaps of its best places (a correlative search, then ICP) and add the overlap to eq. 4's scores (features/scanmatch.py); auto = single view only where it lifts the reference's own pseudo-queries (views apart, true places by pose) in mean reciprocal rank by more than the gain's standard error, and always under the sequence prior (with this alignment the test turned killian off, whose working scans gain: 0.509 -> 0.552)
    candidates: 20            # places verified per working view, the best by eq. 4 (20 against 10: fhw single view 0.350 -> 0.376, with the sequence prior 0.451 -> 0.485, intel 0.648 -> 0.668; acapulco 0.574 -> 0.556; twice the cost)
    weight: 4.0               # a candidate's gain: this x its overlap above the view's worst candidate's x the view's standard deviation of scores over the places (single view, 1.5 -> 4: fhw 0.468 -> 0.553, freiburg-101 0.450 -> 0.950, aces 0.693 -> 0.733; infinite-corridor 0.525 -> 0.496, orebro 0.600 -> 0.575)
    half: 5                   # a submap is the view's scan and those within this many views of it along its sequence, placed by the log's poses (0 = the scan alone; a single-view run's working side is always the scan alone)
    grid_m: 0.1               # submaps are thinned to one point per cell of this side (m)
    inlier_m: 0.2             # an aligned working point within this distance (m) of a reference point overlaps
    violation: 1.0            # the overlap loses this x the share of aligned working points in the reference's free space (short of a reference return by more than margin_m; orebro single view 0.425 -> 0.550 with the submaps)
    margin_m: 0.3             # violation: a point this much (m) short of a reference return is in free space
    headings: 36              # the alignment searches this many evenly spaced headings (a revisit comes from any direction)
    search_m: 2.8             # ... and every shift within this (m) of the candidate's centre, on a grid of search_cell_m, before ICP refines the best 3 (against ICP from 8 headings and no shift at weight 1.5, single view: orebro 0.500 -> 0.575, belgioioso 0.510 -> 0.633, intel 0.417 -> 0.470)
    search_cell_m: 0.4        # the shift grid of the search (m): a point scores next to a reference one
    iterations: 12            # ICP steps from each of the best 3 poses of the search
    relocate: true            # a verified score goes to the reference view of the candidate's submap nearest where the alignment stands the working view (a candidate a few metres off hands it to the true place)
  z_floor: 1.0e-10            # responsibilities z_ij below this are dropped from eq. 4's sum over components
  chunk_size: 256             # working views scored at a time (memory: chunk_size x nonzeros of Z)

evaluate:
  radius_m: 3.0               # a reference view within this distance of a working view is a true place
  heading_deg: null           # also require headings within this many degrees (cameras; null = ignore)
  truth: auto                 # auto | poses | loops | csv: where ground truth comes from (auto = csv, else poses, else loops)
  add_loops: false            # poses: also count reference views joined by a g2o loop edge as true places
  recall_ks: [1, 5, 10]       # recall@k is reported for these k (1, 5 and 10 always)
  use_p_new: true             # multiply each query's confidence by (1 - p_new) when the match gives p_new
  combinations: false         # also fit, match and score every subset of FIM blocks (combinations.csv/.md/.h5; --combinations)
  combination_blocks: null    # units whose non-empty subsets are scored, e.g. [camera1, laser/lines+laser/hu] (null = sensor subsets, each laser type, leave-one-out, the paper's lines+boundary+hu)
  max_combinations: 64        # refuse to fit more subsets than this
  baselines: [cosine, jaccard, tfidf, tfidf-l1]  # nearest-neighbour rows on the full FIM: cosine | jaccard | tfidf (L2, cosine) | tfidf-l1 (DBoW L1 score)
  baselines_per_subset: false # also score the baselines on every subset of blocks
  peers: null                 # raw-data peers in metrics.json, the table and the PR plot: sad | bow | scancontext | range-hist | d2 | seqslam (null = every one the run's sensors allow; [] = none)
  report_queries: null        # working views (positions or ids) with a posterior panel in the report (null = three spread over the views with a true place)

map:
  new_place_threshold: 0.5    # map extend --new-only: a working view joins the map when its p_new is at least this
  extend_max_iter: 8          # map extend: EM iterations at most from the warm start (the model's max_iter bounds it too); the old places' components start converged
  keep_generations: 2         # map extend keeps this many generations (the newest and the ones before it, which runs link to)

parallel:
  jobs: null                  # worker processes for extraction, binarisation and the combination fits (null or 0 = all cores)
  engine: local               # local | dask: a process pool on this machine, or dask.distributed tasks (--engine)
  scheduler: null             # engine dask: scheduler address, e.g. tcp://10.0.0.5:8786 (null = start a LocalCluster of jobs workers)
  chunk_size: 64              # at most this many views per worker task (fewer where a chunk would give under 4 tasks a worker)
