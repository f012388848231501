"""Configuration: the one schema of every key (type, default, valid values, meaning), YAML
loading, ``--set`` overrides, path resolution, canonical form.

:class:`Config` (pydantic, ``extra="forbid"``) is the single source of the defaults: ``bmmplace/default.yaml``
and ``configs/default.yaml`` are generated from it (``scripts/gen_default_config.py``, checked by
the tests).  A user config is validated against it and names only what it changes; an unknown
key or a value of the wrong type is a ``ConfigError`` (exit code 2).  YAML is only ever
safe-loaded.  The library receives the validated configuration as plain, fully defaulted
dicts (:func:`load`); a function called on a partial section takes the schema's defaults with
:func:`section_defaults` and never restates one.

Relative paths in a config file (the keys typed :data:`PathStr`) are taken relative to that
file's folder, so a config naming ``data/x.log`` works from any directory; ``--set`` paths are
taken as given (relative to the working directory).
"""

from __future__ import annotations

import copy
import hashlib
import json
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import yaml
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError

from bmmplace.errors import ConfigError, setting


def _integral(value):
    # YAML `1.0` for an integer key is taken as 1 (as before the schema); 1.5 stays an error.
    if isinstance(value, float) and value.is_integer():
        return int(value)
    return value


Int = Annotated[int, BeforeValidator(_integral)]


class _IsPath:
    """Marks a string key as a file system path (resolved against the config file's folder)."""


PathStr = Annotated[str, _IsPath()]


class Section(BaseModel):
    # strict: no "true" -> True or 1 -> True; ints are taken for float keys (as 1.0).
    model_config = ConfigDict(extra="forbid", strict=True, validate_default=True)


def F(default, description: str, **bounds):  # noqa: N802 - reads as a column of the table below
    """A key: its default, its one-line comment in ``default.yaml`` and any bounds (``ge=``, ``gt=``, ...)."""
    return Field(default=default, description=description, **bounds)


# --------------------------------------------------------------------------- the schema
class Rosbag(Section):
    laser_topic: str | None = F(None, "sensor_msgs/LaserScan topic (null = the bag's only one; none is fine)")
    camera_topics: list[str] | None = F(
        None, "list of sensor_msgs/Image or CompressedImage topics, each its own camera (null = every image topic)"
    )
    pose_topic: str | None = F(
        None,
        "nav_msgs/Odometry, geometry_msgs/PoseStamped or PoseWithCovarianceStamped topic, or tf "
        "(null = the only one, else tf)",
    )
    tf_frames: list[str] = F(["map", "base_link"], "pose_topic tf: the pose is that of the second frame in the first")
    view_every_m: float | None = F(None, "one view every this many metres travelled (null = one per pose message)")
    view_every_s: float | None = F(None, "one view every this many seconds (null = one per pose message)")


class Dataset(Section):
    kind: Literal["laser-log", "image-folders", "sequences", "rosbag"] = F(
        "laser-log", "laser-log | image-folders | sequences | rosbag (see the README's layouts)"
    )
    path: PathStr | None = F(
        None, "laser-log: the CARMEN FLASER / ROBOTLASER1 / g2o log, plain or .gz; rosbag: one bag to split"
    )
    split: float = F(0.5, "laser-log / rosbag path: fraction of scans (views), in time order, forming the reference")
    split_end: float | None = F(
        None,
        "laser-log / rosbag path: the working sequence ends at this fraction of the views (null = the end); "
        "with a map, split 0 makes the whole log the working sequence, and map build takes split 1 as all of it",
    )
    stride: Int = F(1, "keep every n-th view of the input (1 = all)")
    max_views: Int | None = F(None, "keep only the first n views of the input, before the split (null = all)")
    reference: PathStr | None = F(None, "image-folders / sequences: folder of the reference sequence; rosbag: its bag")
    working: PathStr | None = F(None, "image-folders / sequences: folder of the working sequence; rosbag: its bag")
    ground_truth: PathStr | None = F(None, "optional CSV with columns query,matches (matches separated by ';')")
    on_bad_input: Literal["fail", "skip"] = F(
        "fail", "fail | skip: stop at an unreadable frame / malformed line, or skip and count it"
    )
    ordered: bool = F(
        False,
        "image-folders: the files sort in capture order (time-ordered: match.prior auto uses the sequence "
        "prior, SeqSLAM runs)",
    )
    sync_tolerance_s: float | None = F(
        0.1,
        "sequences / rosbag: a view takes the image / scan nearest to it in time only within this many "
        "seconds, else none from that sensor (null = no limit)",
    )
    # rosbag: a ROS1 .bag file or a ROS2 bag folder; topics left null are found by message type
    rosbag: Rosbag = Rosbag()


class WholeImage(Section):
    enabled: bool = F(
        True, "also describe each whole frame (HOG of a thumbnail): the camera speaks where keypoints fail"
    )
    width: Int = F(64, "thumbnail width (pixels) every frame is shrunk (or stretched) to, whatever its size", ge=4)
    height: Int = F(48, "thumbnail height (pixels)", ge=4)
    cell: Int = F(8, "HOG cell side (pixels): 8 gives 8 x 6 cells, 7 x 5 blocks of 36 values", ge=2)


class ExtractVision(Section):
    enabled: bool = F(True, "extract SIFT from the cameras, when the dataset has any")
    n_features: Int = F(200, "SIFT keypoints kept per image (the paper uses 50-200)")
    resize_max_side: Int | None = F(None, "shrink images so the longer side is at most this (pixels; null = as is)")
    upsample_below: Int | None = F(
        320,
        "double images whose longer side is below this before SIFT (Lowe 2004: the smallest scales need the "
        "pixels; 64x32 frames: 12 -> 21 keypoints; null = never)",
        ge=1,
    )
    contrast_threshold: float = F(0.04, "OpenCV SIFT contrastThreshold: lower finds more, weaker keypoints")
    edge_threshold: float = F(10.0, "OpenCV SIFT edgeThreshold: larger keeps more edge-like keypoints")
    sigma: float = F(1.6, "OpenCV SIFT sigma of the first octave's Gaussian")
    whole_image: WholeImage = WholeImage()


class Render(Section):
    headings_deg: list[float] = F(
        [],
        "rendered reference views: for each reference scan, one view rendered from the reference scans around "
        "it at its heading plus each of these offsets (deg), a reference place of its own (a revisit from the "
        "other way sees what the reference scan had behind it; e.g. [180.0]; empty = none)",
    )
    radius_m: float = F(10.0, "rendered views: the reference scans within this distance (m) by pose take part", gt=0)
    join_m: float = F(0.3, "rendered views: consecutive returns closer than this (m) ... are one wall", ge=0)
    join_share: float = F(0.05, "... plus this share of their range (a farther step is a depth jump)", ge=0)


class ExtractLaser(Section):
    enabled: bool = F(True, "extract laser features, when the dataset has a laser")
    render: Render = Render()
    flaser_max_range: float = F(
        81.0, "reader: a FLASER reading at or beyond this (m) is a no-return (Intel writes 81.83)"
    )
    segment_max_points: Int = F(6, "Sec. III-A: incremental short segments hold 2 to this many points", ge=2)
    segment_max_residual: float = F(
        0.05, "a segment stops growing when a point lies farther than this (m) from its TLS line", ge=0
    )
    segment_max_gap: float = F(1.0, "consecutive points farther apart than this (m) never share a segment", ge=0)
    fuse_angle_deg: float = F(
        10.0, "fuse a short segment into a line only if their directions differ by at most this", ge=0
    )
    fuse_offset: float = F(0.15, "... and both its end points lie within this (m) of the line", ge=0)
    fuse_gap: float = F(1.0, "... and it starts within this (m) of the line's last point", ge=0)
    fuse_rms: float = F(0.05, "... and the fused line's RMS residual stays within this (m)", ge=0)
    line_min_length: float = F(2.0, "Table I: a long line is at least this long (m)", ge=0)
    boundary_cap: float = F(20.0, "Table II: readings are clipped to this range (m) before the boundary polygon", ge=0)
    boundary_no_return: Literal["cap", "drop"] = F(
        "cap", "cap | drop: a no-return is a boundary point at boundary_cap, or is left out"
    )
    hu_jump: float = F(0.3, "Sec. III-C: a contour piece breaks where consecutive ranges differ by more (m)", ge=0)
    hu_min_points: Int = F(5, "contour pieces with fewer returns are dropped", ge=2)
    hist_bins: Int = F(40, "laser/ranges: bins of the range histogram", ge=1)
    hist_max_range: float = F(20.0, "laser/ranges: the bins cover [0, this) m; farther returns count in no bin", gt=0)
    polar_sectors: Int = F(12, "laser/polar: bearing sectors over the field of view (15 deg for 180 deg)", ge=1)
    polar_ring_edges: list[float] = F(
        [0.0, 1.0, 2.0, 4.0, 8.0, 16.0], "laser/polar: ring starts (m); the last ring is open and holds no-returns"
    )
    d2_bins: Int = F(
        80,
        "laser/d2: bins of the D2 shape distribution (distances between pairs of end points; 80 bins of "
        "0.25 m against 40 of 0.5 m: recall@1 up on 8 of the 10 shared logs, e.g. killian 0.429 -> 0.453)",
        ge=1,
    )
    d2_max_range: float = F(20.0, "laser/d2: returns within this range (m) take part; the bins cover [0, this) m", gt=0)
    d2_step: Int = F(
        1, "laser/d2: every n-th valid return is an end point (pairs grow as 1/n^2; 1 = every return)", ge=1
    )
    pair_angle_bins: Int = F(
        6,
        "laser/pairs: bins of the angle (0-90 deg) between a pair of D2's end points and the wall's tangent at "
        "each end, times d2_bins distance bins (0 = no pair histogram: then binarise.laser.pairs.enabled false)",
        ge=0,
    )
    pair_tangent_gap: float = F(
        0.5,
        "laser/pairs: an end point's tangent joins its two neighbouring end points when both lie this close (m)",
        gt=0,
    )
    shape_max_range: float = F(20.0, "laser/shape: returns within this range (m) make the contour", gt=0)
    shape_gap: float = F(0.6, "laser/shape: the contour breaks where consecutive returns lie farther apart (m)", gt=0)
    shape_step: float = F(0.1, "laser/shape: the contour is resampled every this many metres", gt=0)
    shape_spacing: float = F(0.5, "laser/shape: one key point (descriptor) every this many metres of contour", gt=0)
    shape_normal_radius: float = F(
        0.3, "laser/shape: the wall's direction at a key point joins the contour this far (m) either side", gt=0
    )
    shape_radii: list[float] = F(
        [0.25, 0.55, 1.05, 1.65, 2.45],
        "laser/shape: outer radii (m) of the rings of the polar grid around a key point; a sample is split between "
        "the two rings whose mid-radii it lies between, and the last radius is a hard cut (between multiples of "
        "shape_step, where a straight wall's samples lie)",
    )
    shape_sectors: Int = F(12, "laser/shape: sectors of angle from the wall's normal", ge=1)


class Extract(Section):
    chunk_size: Int = F(500, "views per checkpointed chunk of a long extraction")
    vision: ExtractVision = ExtractVision()
    laser: ExtractLaser = ExtractLaser()


class WholeImageBits(Section):
    enabled: bool = F(True, "emit the <camera>/whole block from the extracted HOG descriptors")
    levels: Int = F(6, "uniform thermometer bits per HOG value (Hamming = L1 distance in steps)", ge=1)
    z_max: float = F(1.5, "the thresholds span [-z_max, z_max] reference standard deviations", gt=0)


class BinariseVision(Section):
    enabled: bool = F(True, "emit the <camera>/sift blocks (Algorithm 1 on the SIFT descriptors)")
    match_distance: float = F(250.0, "Algorithm 1: a descriptor matches an entry within this L2 distance")
    ratio: float = F(
        0.9,
        "Lowe's ratio test: nearest / second-nearest distance must be below this (0.9: near-duplicate entries "
        "of one feature silence fewer matches; gardenspoint 0.725 -> 0.740, campus 0.8 -> 1.0, "
        "nordland-a 0.542 -> 0.540)",
    )
    ratio_distinct: bool = F(
        False,
        "working views: the ratio test's second entry must be another feature; when the two nearest entries "
        "lie within match_distance of each other (one feature recorded twice) the nearest matches (off: campus "
        "1.0 -> 0.6, gardenspoint 0.740 -> 0.725, nordland-a 0.558 -> 0.554 with it on)",
    )
    min_views: Int = F(1, "drop entries seen in fewer reference views than this")
    max_view_fraction: float = F(1.0, "drop entries seen in more than this fraction of reference views (stop words)")
    pca_dim: Int | None = F(
        None, "project descriptors to this many PCA dimensions fitted on the reference (null = off)"
    )
    block_size: Int = F(4096, "descriptors resolved together per block of the database build (speed and memory only)")
    noise: float = F(
        0.0, "Algorithm 1's relative perturbation of indexed entries during the build (paper: < 0.005; 0 = off)"
    )
    index: Literal["auto", "exact", "flann"] = F(
        "auto",
        "exact | flann | auto: search of earlier entries (auto = flann from auto_threshold descriptors of dim > 16)",
    )
    auto_threshold: Int = F(
        200000, "auto uses flann from this many reference descriptors (below it exact is as fast; bench_vision.py)"
    )
    flann_trees: Int = F(4, "flann: randomized KD-trees per index level (OpenCV FLANN)")
    flann_checks: Int = F(
        64, "flann: leaves visited per query and level (32: entries -1.1 % vs exact at 300k; 64: -0.5 %)"
    )
    index_buffer: Int = F(16384, "flann: newest entries searched by brute force before they become an index level")
    whole_image: WholeImageBits = WholeImageBits()


class LaserLines(Section):
    enabled: bool = F(True, "laser/lines: emit the block (Table I)")
    distance_bounds: list[float] = F([2.0, 4.0], "Table I: line distance classes under 2 m, 2-4 m, 4+ m")
    counts: list[Int] = F([1, 2, 3], "Table I: one bit per class for at least this many lines")


class LaserBoundary(Section):
    enabled: bool = F(True, "laser/boundary: emit the block (Table II)")
    area: list[float] = F([2.0, 4.0, 8.0], "Table II rows 0-2: area at least this (m2)")
    max_dim: list[float] = F([4.0, 8.0, 16.0], "Table II rows 3-5: MaxDim at least this (m)")
    ratio: list[float] = F([1.0, 4.0, 8.0], "Table II rows 6-8: MaxDim/MinDim at least this (row 6 is always true)")


class LaserRanges(Section):
    enabled: bool = F(True, "laser/ranges: emit the block (range histogram bits)")
    soft: bool = F(
        True,
        "laser/ranges: bits from the soft histogram (each return split between the two "
        "nearest bin centres); false = hard bins",
    )
    shares: list[float] = F(
        [0.005, 0.01, 0.02, 0.04, 0.08, 0.16],
        "laser/ranges: thermometer bits, a bin holds at least this share of returns (a geometric ladder)",
    )
    scales: list[Int] = F(
        [1, 4], "laser/ranges: bits for bins of k merged neighbours, one entry per k ([1, 4]: 0.5 m and 2 m bins)"
    )


class LaserPolar(Section):
    enabled: bool = F(
        False, "laser/polar: emit the block (heading-bound bits; lowered the fused recall@1 on intel, aces, killian)"
    )
    min_share: list[float] = F(
        [0.05, 0.1, 0.2, 0.4],
        "laser/polar: one bit per share, set when this share of the sector's beams end in the cell",
    )
    dilate: Int = F(1, "laser/polar: a bit is set if the cell or one of this many angular neighbours is occupied")


class LaserHu(Section):
    enabled: bool = F(True, "laser/hu: emit the block (Algorithm 1 on the contour pieces' Hu vectors)")
    match_distance: float = F(
        0.5, "log-Hu vectors (first `invariants` of them) within this L2 distance match one entry"
    )
    ratio: float = F(
        1.0, "ratio test on nearest / second-nearest distance (1.0 = off: pieces repeat, e.g. straight walls)"
    )
    min_views: Int = F(1, "drop entries seen in fewer reference views than this")
    max_view_fraction: float = F(
        0.25, "drop entries seen in more than this fraction of reference views (straight-wall stop words)"
    )
    invariants: Int = F(4, "use Hu's first k invariants (h5-h7 are near 0 and flip sign on near-symmetric pieces)")


class LaserD2(Section):
    enabled: bool = F(True, "laser/d2: emit the block (heading-invariant shape of the room)")
    levels: Int = F(
        32, "laser/d2: uniform thermometer bits per bin (Hamming = L1 distance in steps of top/levels)", ge=1
    )
    top: float = F(
        0.1,
        "laser/d2: the highest threshold, a share of the end-point pairs (near the 99th percentile of "
        "a 0.25 m bin on the shared logs; 64 levels instead of 32 lost on 7 of the 10)",
        gt=0,
    )
    scales: list[Int] = F([1], "laser/d2: bits for bins of k merged neighbours (thresholds times k)")


class LaserPairs(Section):
    enabled: bool = F(
        True, "laser/pairs: emit the block (pair distances by their angle to the walls, heading-invariant)"
    )
    levels: Int = F(
        32, "laser/pairs: uniform thermometer bits per cell (Hamming = L1 distance in steps of top/levels)", ge=1
    )
    top: float = F(
        0.02,
        "laser/pairs: the highest threshold, a share of the pairs' ends (near the 99th percentile of a cell)",
        gt=0,
    )


class LaserShape(Section):
    enabled: bool = F(True, "laser/shape: emit the block (bag of words of the contour's local shape contexts)")
    words: Int = F(1000, "laser/shape: words per vocabulary (k-means on the reference's shape contexts)", ge=1)
    vocabularies: Int = F(
        4,
        "laser/shape: independent vocabularies (own k-means++ seeding), one bit per vocabulary and word "
        "(1 vocabulary of 500 words instead of 4 of 1000, hard cells: shape bits alone by cosine on 5 logs "
        "0.24-0.46 against 0.32-0.64)",
        ge=1,
    )
    fit_max_descriptors: Int = F(
        50000, "laser/shape: k-means runs on at most this many reference descriptors (a seeded sample)", ge=1
    )


class BinariseLaser(Section):
    lines: LaserLines = LaserLines()
    boundary: LaserBoundary = LaserBoundary()
    ranges: LaserRanges = LaserRanges()
    d2: LaserD2 = LaserD2()
    pairs: LaserPairs = LaserPairs()
    polar: LaserPolar = LaserPolar()
    hu: LaserHu = LaserHu()
    shape: LaserShape = LaserShape()


class Binarise(Section):
    vision: BinariseVision = BinariseVision()
    laser: BinariseLaser = BinariseLaser()


class Fim(Section):
    blocks: str | list[str] | None = F(None, "FIM row blocks to use, e.g. [laser/lines, camera1/sift] (null = all)")
    drop_constant: bool = F(True, "drop feature rows constant over the reference views (e.g. Table II row 6)")


class Model(Section):
    method: Literal["em", "vb"] = F("em", "em (eqs. 1-3, MAP with a Beta prior) | vb (variational Bayes)")
    n_components: Int | Literal["views", "bic"] = F(
        "views", "an integer, views (one component per reference view) or bic (search bic_range)"
    )
    bic_range: list[Int] = F([2, 64], "bic: smallest and largest number of components tried")
    max_iter: Int = F(100, "EM / VB iterations at most")
    tol: float = F(
        0.001,
        "stop when the lower bound changes by less than this (per view); 1e-3 against 1e-4: train-em on fhw "
        "53 -> 32 EM iterations, aces 73 -> 35, recall@1 of every laser log's single view alike and fhw's "
        "sequence prior 0.692 -> 0.688 (one full results run of all 13 sets at each)",
    )
    n_init: Int = F(1, "random starts; the best lower bound is kept")
    init: Literal["auto", "views", "kmeans++", "random"] = F(
        "auto", "auto | views | kmeans++ | random (auto = views when M = number of views)"
    )
    beta_prior: list[float] = F(
        [1.01, 1.01], "em: Beta(a, b) smoothing of Theta in the M-step (MAP), keeps Theta off 0 and 1"
    )
    vb_beta_prior: list[float] = F(
        [0.01, 0.01],
        "vb: Beta(a, b) prior on Theta; sparse, or the ELBO merges all views into one "
        "component ([1, 1]: intel M 455 -> 1)",
    )
    mean_prior_strength: float = F(
        0.0, "extra pseudo-views drawn from the mean view: prior Beta(a + s*mean, b + s*(1-mean))"
    )
    noise: Literal["estimated", "fixed", "none"] = F(
        "estimated", "estimated | fixed | none: detector channel per block, P(x=1|theta) = fp + theta*(1-fp-fn)"
    )
    false_positive: float = F(
        0.5, "channel p(seen | absent); estimated: an upper bound on the share of unset bits set noise_lag views later"
    )
    false_negative: float = F(
        0.8, "fixed: channel p(missed | present); estimated: 1 - share of bits seen again noise_lag views later"
    )
    noise_lag: Int = F(
        3,
        "estimated: the rates come from reference views this many apart in the sequence, as a working view "
        "is a few metres and a day from its place's reference view (against 1, the next view: with the sequence "
        "prior freiburg-101 0.750 -> 0.850, nordland-a 0.758 -> 0.782, belgioioso 0.469 -> 0.490, killian "
        "0.694 -> 0.704; single view within a query or two; 5 lost gardenspoint-day 0.765 -> 0.745)",
    )
    noise_per_bit: list[str] = F(
        ["laser/shape"],
        "blocks (names or fnmatch patterns, e.g. 'camera*/sift') whose false-positive rate is per bit: the "
        "block's rate times the bit's share of reference views over the block's mean, so a common word shared "
        "with a place counts for little and a rare one for much, as inverse document frequency ([] = one rate "
        "per block: fusion below cosine NN on aces 0.653 / 0.680 and killian 0.522 / 0.524, laser/shape alone "
        "fhw 0.363 -> 0.447, intel 0.366 -> 0.403, killian 0.411 -> 0.444; camera*/sift too: campus 1.000 -> 0.800)",
    )
    weighting: Literal["none", "per-bit", "learnt"] = F(
        "learnt",
        "none | per-bit | learnt: block weights on the log-likelihood (learnt: best or tied on "
        "intel, aces, killian, campus, sample)",
    )
    learn_window: Int = F(
        2,
        "learnt: a reference view's true places are those within this many views of it (when the reference "
        "has no poses; else evaluate.radius_m)",
    )
    learn_max_views: Int = F(400, "learnt: reference views sampled for the leave-one-out weight search")
    learn_pairs: Literal["neighbours", "apart", "revisits", "both", "auto"] = F(
        "apart",
        "learnt: neighbours = a reference view is matched against every other one; apart = only against the "
        "views more than learn_window views away in the sequence, its true places those within the radius by "
        "pose (a working view is never the scan taken a moment after; without poses, or with fewer than 10 such "
        "views, neighbours; apart against neighbours: mixture below cosine NN on 3 sets instead of 6, e.g. "
        "aces 0.600 -> 0.640, killian 0.502 -> 0.511); revisits = only against "
        "views of another pass (by pose: the robot left the radius and came back), as a working view is; "
        "both = each pseudo-query once each way; auto = revisits from 30 revisited views on, else neighbours "
        "(revisits: orebro 0.425 -> 0.475, infinite-corridor 0.405 -> 0.437, but lower on 5 of the 10 logs)",
    )
    temperature: Literal["learnt", "none"] = F(
        "none",
        "learnt | none: divide eq. 4's place scores by a temperature fitted on the reference (leave-one-out "
        "log loss of the best match); with weighting learnt it comes out near 1 (intel 0.94, killian 1.02, "
        "campus 1.06), with weighting none 3-4 and far better calibrated",
    )
    weight_concentration: float | None = F(
        None, "vb: Dirichlet prior on alpha (null = 1/M); small values prune components"
    )
    prune_threshold: float = F(0.01, "vb: drop components explaining fewer expected views than this")
    resp_truncate: float = F(1.0e-07, "responsibilities below this are left out of the M-step sums (sparse X.T @ Z)")
    precision: Literal["auto", "float32", "float64"] = F(
        "auto",
        "auto | float32 | float64 (auto: float64 while features x components <= 4e6; with a sparse Theta, "
        "which is float64, the E-step's gather in float32)",
    )
    threads: Int = F(0, "threads for the sparse products (0 = all cores)")
    storage: Literal["auto", "dense", "sparse"] = F(
        "auto",
        "auto | dense | sparse: Theta as features x components, or as stored entries plus one background "
        "value per component and block (time and memory linear in the nonzeros; exact for method em with "
        "mean_prior_strength 0; auto: sparse there when features x components > 25 million)",
    )
    e_step: Literal["auto", "exact", "truncated"] = F(
        "auto",
        "auto | exact | truncated: with a sparse Theta, the E-step over every (view, component) pair that "
        "shares a stored bit (quadratic in the views for a fixed vocabulary), or truncated to model.candidates "
        "components per view found by an inverted index capped at model.postings components per feature "
        "(linear; auto: truncated from 20,000 components on)",
    )
    candidates: Int = F(32, "truncated E-step: candidate components searched per view (plus its start component)")
    postings: Int = F(
        64,
        "truncated E-step: components kept per feature in the capped inverted index (32 found the best "
        "component of 87 % of re-observed views at 128,000 route views, 64 of 98 %)",
    )


class Verify(Section):
    enabled: bool | Literal["auto"] = F(
        True,
        "true | false | auto: with laser scans on both sides, align each working view's scan (single view) or "
        "local submap (sequence prior) to the reference submaps of its best places (a correlative search, then "
        "ICP) and add the overlap to eq. 4's scores (features/scanmatch.py); auto = single view only where it "
        "lifts the reference's own pseudo-queries (views apart, true places by pose) in mean reciprocal rank by "
        "more than the gain's standard error, and always under the sequence prior (with this alignment the "
        "test turned killian off, whose working scans gain: 0.509 -> 0.552)",
    )
    candidates: Int = F(
        20,
        "places verified per working view, the best by eq. 4 (20 against 10: fhw single view 0.350 -> 0.376, "
        "with the sequence prior 0.451 -> 0.485, intel 0.648 -> 0.668; acapulco 0.574 -> 0.556; twice the cost)",
        ge=1,
    )
    weight: float = F(
        4.0,
        "a candidate's gain: this x its overlap above the view's worst candidate's x the view's standard "
        "deviation of scores over the places (single view, 1.5 -> 4: fhw 0.468 -> 0.553, freiburg-101 "
        "0.450 -> 0.950, aces 0.693 -> 0.733; infinite-corridor 0.525 -> 0.496, orebro 0.600 -> 0.575)",
        ge=0,
    )
    half: Int = F(
        5,
        "a submap is the view's scan and those within this many views of it along its sequence, placed by the "
        "log's poses (0 = the scan alone; a single-view run's working side is always the scan alone)",
        ge=0,
    )
    grid_m: float = F(0.1, "submaps are thinned to one point per cell of this side (m)", gt=0)
    inlier_m: float = F(0.2, "an aligned working point within this distance (m) of a reference point overlaps", gt=0)
    violation: float = F(
        1.0,
        "the overlap loses this x the share of aligned working points in the reference's free space (short "
        "of a reference return by more than margin_m; orebro single view 0.425 -> 0.550 with the submaps)",
        ge=0,
    )
    margin_m: float = F(0.3, "violation: a point this much (m) short of a reference return is in free space", gt=0)
    headings: Int = F(
        36, "the alignment searches this many evenly spaced headings (a revisit comes from any direction)", ge=1
    )
    search_m: float = F(
        2.8,
        "... and every shift within this (m) of the candidate's centre, on a grid of search_cell_m, before ICP "
        "refines the best 3 (against ICP from 8 headings and no shift at weight 1.5, single view: orebro "
        "0.500 -> 0.575, belgioioso 0.510 -> 0.633, intel 0.417 -> 0.470)",
        ge=0,
    )
    search_cell_m: float = F(0.4, "the shift grid of the search (m): a point scores next to a reference one", gt=0)
    iterations: Int = F(12, "ICP steps from each of the best 3 poses of the search", ge=1)
    relocate: bool = F(
        True,
        "a verified score goes to the reference view of the candidate's submap nearest where the alignment "
        "stands the working view (a candidate a few metres off hands it to the true place)",
    )


class Match(Section):
    prior: Literal["auto", "uniform", "sequence", "file"] = F(
        "auto",
        "auto | uniform | sequence | file: the prior P(V=i) of eq. 4 (auto = sequence on time-ordered data: "
        "laser logs, sequences, image folders with dataset.ordered; else uniform)",
    )
    prior_file: PathStr | None = F(None, "prior: file -> CSV of one weight per reference place, in place order")
    adapt_weights: bool = F(
        True,
        "time-ordered working views, prior uniform or file: refine the learnt block weights on the working log "
        "itself, without labels, so that consecutive working views fall on places the sequence prior links "
        "(window and sequence_radius_m); single view up on 6 of the 12 time-ordered sets, down on none (under "
        "the sequence prior it lost on 3 of them, so that prior keeps the learnt weights)",
    )
    adapt_strength: float = F(
        0.3,
        "adapt_weights: penalty on the squared change of each log weight from the learnt one (0.1 won more "
        "on orebro and killian but lost on edmonton, belgioioso, fhw; 1.0 lost on freiburg-101, orebro)",
        ge=0,
    )
    sequence_window: Int = F(2, "prior: sequence -> the filter moves the belief up to this many places either way")
    sequence_radius_m: float | None = F(
        2.0,
        "prior: sequence -> ... and to every reference place within this many metres of it, by the reference "
        "poses, so a place the reference passes twice is one state of the chain (laser logs: 8 of 10 up, e.g. "
        "freiburg-101 0.700 -> 0.900, fhw 0.350 -> 0.401, none down; null or no poses = along the sequence only)",
    )
    sequence_motion: Literal["auto", "window", "directed"] = F(
        "auto",
        "prior: sequence -> window = the belief spreads up to sequence_window places either way (and over "
        "sequence_radius_m); directed = the state is the place and the direction the working views run along "
        "the reference, moving 0 to sequence_window places that way (a route seen again in either direction); "
        "auto = directed when the reference has no poses, else window (images: gardenspoint-day 0.855 -> 0.900, "
        "nordland-a 0.706 -> 0.758; on the laser logs' maps, with the radius links, mixed)",
    )
    sequence_turn: float = F(
        0.05,
        "prior: sequence, directed -> share of the belief that turns round at each view (0.01-0.05 alike)",
        ge=0,
        le=1,
    )
    sequence_learn_iter: Int = F(
        10,
        "prior: sequence, directed, smoothing -> Baum-Welch passes re-estimating the chain's shares of a move of "
        "0 to sequence_window places and of sequence_turn on the working views themselves, as the two logs' "
        "speeds and frame rates fix them (nordland-a 0.782 -> 0.942, gardenspoint-day 0.900 alike; 0 = the "
        "uniform moves; on the laser logs' maps the learnt window lost, so it is the directed chain's only)",
        ge=0,
    )
    sequence_window_max: Int = F(
        8,
        "prior: sequence_learn_iter -> the directed chain also tries the windows 3, 4, 6, 8, ... above "
        "sequence_window up to this and keeps the one whose learnt chain explains the working views best (BIC), "
        "so a working log at another frame rate than the reference is followed (every third nordland-a frame: "
        "0.05 -> 1.00; narrower windows lost on short logs; 0 = sequence_window only)",
        ge=0,
    )
    sequence_learn_max_views: Int = F(
        2000,
        "prior: sequence_learn_iter -> learn the moves and window on at most this many consecutive working views "
        "from the middle of the log, then apply them to every view (the search costs some 10-30 passes of the chain; "
        "scripts/bench_sequence.py; 0 = every view)",
        ge=0,
    )
    sequence_learn_strength: float = F(
        0.1,
        "prior: sequence_learn_iter -> Dirichlet prior of this many pseudo-transitions per working view at the "
        "uniform moves and sequence_turn, so a short or ambiguous log stays near them (0 = Baum-Welch as is)",
        ge=0,
    )
    sequence_floor: float = F(0.01, "prior: sequence -> share of the prior spread uniformly, to recover when lost")
    sequence_smoothing: bool = F(
        True,
        "prior: sequence -> forward-backward: each view's posterior given the whole working sequence (batch "
        "runs; false = the forward filter, given the views so far, as online)",
    )
    sequence_outlier: float | Literal["auto"] = F(
        "auto",
        "prior: sequence -> a view's place evidence is (1 - this) x its single-view posterior + this, so one "
        "misleading view moves the belief by at most log(1/this) (0 = eq. 4's likelihood as is); auto = 0.1 on "
        "the directed chain, whose learnt moves hold the belief on the route (gardenspoint-day 0.900 -> 0.940, "
        "nordland-a 0.942 -> 1.000), and 0.01 on the window chain over a map (laser logs: 0.05 lost aces 0.693 "
        "-> 0.480); 0 on the directed chain under contrast evidence, which bounds each view's pull by itself",
    )
    sequence_evidence: Literal["contrast", "posterior"] = F(
        "contrast",
        "prior: sequence -> what a view tells the chain: contrast = its scores in units of their own standard "
        "deviation over the places, times sequence_contrast (SeqSLAM's local contrast: every view speaks alike, "
        "however many bits it has); posterior = its single-view posterior, with the outlier share",
    )
    sequence_contrast: float | Literal["auto"] = F(
        "auto",
        "prior: sequence_evidence contrast -> nats per standard deviation of a view's scores; auto = 0.3 on the "
        "directed chain (a route: gardenspoint-day 0.945 -> 0.980, its copies at night / 640x360 / 160x120 0.910 / "
        "0.860 / 0.910 -> 0.975 / 0.955 / 0.970, nordland-a 1.000 alike; 0.1 lost nordland-a's exact frames, 0.03 "
        "its route) and 12 on the window chain (a map: laser logs fhw 0.688 -> 0.738, belgioioso 0.980 -> 1.000, "
        "intel 0.772 -> 0.777, killian 0.712 -> 0.714, the other six alike; 10 and 15 each lost a query somewhere, "
        "0.3 lost five of six)",
    )
    confidence_radius_m: float | None = F(
        3.0,
        "a match's confidence: the posterior mass of the reference places within this many metres of the best "
        "one, by the reference poses — the probability that the working view was taken near the reported place "
        "(AUC-PR on the laser logs, e.g. aces 0.381 -> 0.458, killian 0.291 -> 0.309); null or no poses = the "
        "best place's own posterior",
    )
    new_place_prior: float = F(
        0.1, "prior probability that a working view is a new place (background hypothesis of p_new)"
    )
    verify: Verify = Verify()
    z_floor: float = F(1.0e-10, "responsibilities z_ij below this are dropped from eq. 4's sum over components")
    chunk_size: Int = F(256, "working views scored at a time (memory: chunk_size x nonzeros of Z)")


class Evaluate(Section):
    radius_m: float = F(3.0, "a reference view within this distance of a working view is a true place")
    heading_deg: float | None = F(None, "also require headings within this many degrees (cameras; null = ignore)")
    truth: Literal["auto", "poses", "loops", "csv"] = F(
        "auto", "auto | poses | loops | csv: where ground truth comes from (auto = csv, else poses, else loops)"
    )
    add_loops: bool = F(False, "poses: also count reference views joined by a g2o loop edge as true places")
    recall_ks: list[Int] = F([1, 5, 10], "recall@k is reported for these k (1, 5 and 10 always)")
    use_p_new: bool = F(True, "multiply each query's confidence by (1 - p_new) when the match gives p_new")
    combinations: bool = F(
        False, "also fit, match and score every subset of FIM blocks (combinations.csv/.md/.h5; --combinations)"
    )
    combination_blocks: list[str] | None = F(
        None,
        "units whose non-empty subsets are scored, e.g. [camera1, laser/lines+laser/hu] (null = sensor "
        "subsets, each laser type, leave-one-out, the paper's lines+boundary+hu)",
    )
    max_combinations: Int = F(64, "refuse to fit more subsets than this")
    baselines: list[str] = F(
        ["cosine", "jaccard", "tfidf", "tfidf-l1"],
        "nearest-neighbour rows on the full FIM: cosine | jaccard | tfidf (L2, cosine) | tfidf-l1 (DBoW L1 score)",
    )
    baselines_per_subset: bool = F(False, "also score the baselines on every subset of blocks")
    peers: list[Literal["sad", "bow", "scancontext", "range-hist", "d2", "seqslam"]] | None = F(
        None,
        "raw-data peers in metrics.json, the table and the PR plot: sad | bow | scancontext | range-hist | d2 | "
        "seqslam (null = every one the run's sensors allow; [] = none)",
    )
    report_queries: list[Int | str] | None = F(
        None,
        "working views (positions or ids) with a posterior panel in the report (null = three spread "
        "over the views with a true place)",
    )


class Map(Section):
    new_place_threshold: float = F(
        0.5, "map extend --new-only: a working view joins the map when its p_new is at least this", ge=0, le=1
    )
    extend_max_iter: Int = F(
        8,
        "map extend: EM iterations at most from the warm start (the model's max_iter bounds it too); "
        "the old places' components start converged",
        ge=1,
    )
    keep_generations: Int = F(
        2, "map extend keeps this many generations (the newest and the ones before it, which runs link to)", ge=1
    )


class Parallel(Section):
    # Not part of any stage's cache key: every engine and job count gives the same artifacts.
    jobs: Int | None = F(
        None, "worker processes for extraction, binarisation and the combination fits (null or 0 = all cores)", ge=0
    )
    engine: Literal["local", "dask"] = F(
        "local", "local | dask: a process pool on this machine, or dask.distributed tasks (--engine)"
    )
    scheduler: str | None = F(
        None, "engine dask: scheduler address, e.g. tcp://10.0.0.5:8786 (null = start a LocalCluster of jobs workers)"
    )
    chunk_size: Int = F(
        64, "at most this many views per worker task (fewer where a chunk would give under 4 tasks a worker)", ge=1
    )


class Config(Section):
    """bmmplace configuration: every key with its default.  A config file names only what it
    changes; an unknown key is an error.  Any key can be overridden on the command line with
    --set DOTTED.KEY=VALUE (the value is read as a YAML scalar or list).
    `bmmplace config show -c FILE` prints the effective configuration."""

    seed: Int = F(0, "seeds every random choice (Algorithm 1 noise, PCA, EM starts)")
    dataset: Dataset = Dataset()
    extract: Extract = Extract()
    binarise: Binarise = Binarise()
    fim: Fim = Fim()
    model: Model = Model()
    match: Match = Match()
    evaluate: Evaluate = Evaluate()
    map: Map = Map()
    parallel: Parallel = Parallel()


# --------------------------------------------------------------------------- defaults


def defaults() -> dict:
    """The default configuration as plain dicts (a fresh copy)."""
    return Config().model_dump()


def section_defaults(dotted: str, partial: dict | None = None) -> dict:
    """The defaults of one section (e.g. ``"binarise.laser"``), with ``partial`` deep-merged over them.

    For a library function called on a partial section (tests, scripts): it fills in what the
    caller left out from the schema instead of restating defaults.
    """
    node = defaults()
    for part in dotted.split("."):
        node = node[part]
    return _deep_merge(node, partial or {})


def choices(dotted: str) -> tuple[str, ...]:
    """The valid words of a key typed by a ``Literal`` (e.g. ``"evaluate.truth"``), in schema order."""
    model, parts = Config, dotted.split(".")
    for part in parts[:-1]:
        model = _strip(model.model_fields[part].annotation)
    members, _ = _members(model.model_fields[parts[-1]].annotation)
    return tuple(c for m in members if typing.get_origin(m) is Literal for c in typing.get_args(m))


def _deep_merge(base: dict, override: dict) -> dict:
    out = copy.deepcopy(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


# --------------------------------------------------------------------------- error messages


def _type_name(value) -> str:
    return "null" if value is None else type(value).__name__


def _strip(ann):
    """``Annotated[X, ...]`` -> X."""
    while typing.get_origin(ann) is Annotated:
        ann = typing.get_args(ann)[0]
    return ann


def _members(ann) -> tuple[list, bool]:
    """The non-null members of a union (or ``[ann]``) and whether null is allowed."""
    ann = _strip(ann)
    if typing.get_origin(ann) in (Union, types.UnionType):
        args = [_strip(a) for a in typing.get_args(ann)]
        return [a for a in args if a is not type(None)], type(None) in args
    return [ann], False


def _is_section(ann) -> bool:
    return isinstance(ann, type) and issubclass(ann, Section)


_NOUN = {
    bool: ("true or false", "booleans"),
    int: ("an integer", "integers"),
    float: ("a number", "numbers"),
    str: ("a string", "strings"),
}


def _expected(ann) -> str:
    """What a key takes, in words: 'an integer', 'a list of numbers', 'a string or a list of strings'."""
    members, nullable = _members(ann)
    words = []
    for m in members:
        if typing.get_origin(m) is list:
            inner, _ = _members(typing.get_args(m)[0])
            words.append("a list of " + " or ".join(_NOUN[i][1] for i in inner if i in _NOUN))
        elif typing.get_origin(m) is Literal:
            words.append("one of " + ", ".join(typing.get_args(m)))
        else:
            words.append(_NOUN.get(m, (getattr(m, "__name__", str(m)),))[0])
    return " or ".join(words) + (" or null" if nullable else "")


def _set_example(key: str, default) -> str:
    if isinstance(default, bool):
        return f"e.g. {setting(key, 'true' if default else 'false')}"
    if isinstance(default, list):
        return f"e.g. {setting(key, json.dumps(default))}"
    if default is None:
        return f"e.g. {setting(key, 'null')} (see configs/default.yaml)"
    return f"e.g. {setting(key, default)}"


def _lookup(data, parts):
    node = data
    for part in parts:
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def _config_error(err: ValidationError, data: dict, path) -> ConfigError:
    """The first problem pydantic found, as one ConfigError in bmmplace's words."""
    first = err.errors()[0]
    model, parts, field = Config, [], None
    loc = list(first["loc"])
    while loc and model is not None and isinstance(loc[0], str) and loc[0] in model.model_fields:
        name = loc.pop(0)
        parts.append(name)
        field = model.model_fields[name]
        model = _strip(field.annotation) if _is_section(_strip(field.annotation)) else None
    dotted = ".".join(parts)
    if first["type"] == "extra_forbidden" and loc:
        under = f" under {dotted}" if dotted else ""
        known = ", ".join(sorted(model.model_fields)) if model is not None else "none"
        return ConfigError(
            f"unknown key {'.'.join([*parts, str(loc[0])])!r}", path=path, hint=f"known keys{under}: {known}"
        )
    value = _lookup(data, parts)
    limit = next(((word, first["ctx"][k]) for k, word in _BOUNDS.items() if k in first.get("ctx", {})), None)
    if limit is not None and field is not None:
        return ConfigError(
            f"{dotted} must be {limit[0]} {limit[1]}, not {value!r}",
            path=path,
            hint=_set_example(dotted, field.default),
        )
    if field is None or _is_section(_strip(field.annotation)):
        what = dotted or "the configuration"
        return ConfigError(
            f"{what} must be a mapping, not {_type_name(value)} {value!r}",
            path=path,
            hint="see configs/default.yaml for its keys",
        )
    members, _ = _members(field.annotation)
    default = field.default
    if members == [bool]:
        return ConfigError(
            f"{dotted} must be true or false, not {value!r}", path=path, hint=_set_example(dotted, default)
        )
    if all(typing.get_origin(m) is Literal for m in members):
        options = [c for m in members for c in typing.get_args(m)]
        return ConfigError(
            f"{dotted} must be one of {', '.join(options)}, not {value!r}",
            path=path,
            hint=f"e.g. {setting(dotted, options[0])}",
        )
    words = [c for m in members if typing.get_origin(m) is Literal for c in typing.get_args(m)]
    if words:
        # e.g. model.n_components: an integer or a word
        return ConfigError(
            f"{dotted} must be a number or one of {', '.join(words)}, not {value!r}",
            path=path,
            hint=_set_example(dotted, default),
        )
    return ConfigError(
        f"{dotted} must be {_expected(field.annotation)}, not {_type_name(value)} {value!r}",
        path=path,
        hint=_set_example(dotted, default),
    )


_BOUNDS = {"ge": "at least", "gt": "more than", "le": "at most", "lt": "less than"}


def _check_keys(data, path, prefix: str = "") -> None:
    for key, value in data.items():
        if not isinstance(key, str):
            raise ConfigError(f"key {prefix}{key!r} is not a string", path=path, hint="use plain words as keys")
        if isinstance(value, dict):
            _check_keys(value, path, f"{prefix}{key}.")


def validate(data: dict, path=None) -> Config:
    """``data`` (a partial configuration) checked against the schema, defaults filled in."""
    if not isinstance(data, dict):
        raise ConfigError(
            "the configuration must be a mapping of keys to values",
            path=path,
            hint="see configs/default.yaml for the layout",
        )
    _check_keys(data, path)
    try:
        return Config.model_validate(data)
    except ValidationError as err:
        raise _config_error(err, data, path) from None


# --------------------------------------------------------------------------- loading


def parse_set(item: str) -> tuple[list[str], Any]:
    """``a.b.c=VALUE`` -> (["a", "b", "c"], parsed YAML scalar or list)."""
    if "=" not in item:
        raise ConfigError(f"--set {item!r} is not KEY=VALUE", hint="e.g. --set dataset.split=0.5")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set {item!r} has an empty key", hint="e.g. --set dataset.split=0.5")
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError as err:
        raise ConfigError(
            f"--set {key}: value {raw!r} is not valid YAML", hint="quote strings with special characters"
        ) from err
    if isinstance(value, dict):
        raise ConfigError(f"--set {key}: give one key at a time, not a mapping", hint=f"e.g. --set {key}.SUBKEY=VALUE")
    return key.split("."), value


def _nest(keys: list[str], value):
    out = value
    for key in reversed(keys):
        out = {key: out}
    return out


def load_file(path) -> dict:
    """Safe-load a YAML config file; must be a mapping (an empty file is an empty mapping)."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError as err:
        raise ConfigError("config file not found", path=p, hint="check the path given to -c/--config") from err
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(
            f"cannot read config file: {getattr(err, 'strerror', None) or err}",
            path=p,
            hint="give a readable UTF-8 YAML file",
        ) from err
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        line = None if mark is None else mark.line + 1
        raise ConfigError("not valid YAML", path=p, line=line, hint="fix the syntax; see configs/default.yaml") from err
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(
            f"the config must be a mapping of keys to values, not a {_type_name(data)}",
            path=p,
            hint="see configs/default.yaml for the layout",
        )
    return data


def _path_keys(model: type[Section] = Config, prefix: tuple[str, ...] = ()):
    """Dotted key tuples of every path-typed key in the schema."""
    for name, field in model.model_fields.items():
        ann = _strip(field.annotation)
        if _is_section(ann):
            yield from _path_keys(ann, (*prefix, name))
            continue
        metadata = list(field.metadata)
        for m in typing.get_args(field.annotation):
            metadata += list(getattr(m, "__metadata__", ()))
        if any(isinstance(m, _IsPath) for m in metadata):
            yield (*prefix, name)


def _resolve_paths(data: dict, folder: Path) -> dict:
    """Relative paths given in a config file, made relative to the file's folder."""
    out = copy.deepcopy(data)
    for keys in _path_keys():
        node = out
        for part in keys[:-1]:
            node = node.get(part) if isinstance(node, dict) else None
        value = node.get(keys[-1]) if isinstance(node, dict) else None
        if isinstance(value, str) and value and not value.startswith("~") and not Path(value).is_absolute():
            node[keys[-1]] = str((folder / value).resolve())
    return out


def load(path=None, sets: tuple[str, ...] | list[str] = ()) -> dict:
    """The effective configuration: defaults, then the file, then each ``--set`` in order.

    Returns plain, fully defaulted dicts.  Relative paths in the file are resolved against the
    file's folder; ``--set`` values are taken as given.
    """
    data: dict = {}
    cfg = validate(data)
    if path is not None:
        data = load_file(path)
        validate(data, path)
        data = _resolve_paths(data, Path(path).resolve().parent)
        cfg = validate(data, path)
    for item in sets:
        keys, value = parse_set(item)
        data = _deep_merge(data, _nest(keys, value))
        cfg = validate(data, "--set")
    return cfg.model_dump()


def canonical_json(obj) -> str:
    """Sorted keys, no whitespace: equal configs give equal strings (and hashes)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def dump(cfg: dict) -> str:
    """The configuration as YAML, without internal keys."""
    clean = {k: v for k, v in cfg.items() if not k.startswith("_")}
    return yaml.safe_dump(clean, sort_keys=False, default_flow_style=None)


# --------------------------------------------------------------------------- default.yaml


def _yaml_value(value) -> str:
    text = yaml.safe_dump(value, default_flow_style=True, width=10_000).strip()
    return text[:-3].strip() if text.endswith("...") else text


def _comment_column(depth: int) -> int:
    return 36 if depth >= 3 else 30


def _yaml_lines(model: Section, depth: int) -> list[str]:
    lines = []
    indent = "  " * depth
    for name, field in type(model).model_fields.items():
        value = getattr(model, name)
        if isinstance(value, Section):
            if depth == 0:
                lines.append("")
            lines.append(f"{indent}{name}:")
            lines += _yaml_lines(value, depth + 1)
            continue
        text = f"{indent}{name}: {_yaml_value(field.default)}"
        col = _comment_column(depth)
        text = text.ljust(col) if len(text) < col else text + "  "
        lines.append(f"{text}# {field.description}")
    return lines


def default_yaml() -> str:
    """The text of ``default.yaml``: every key, its default and its one-line comment, from :class:`Config`."""
    header = [f"# {line.strip()}" for line in (Config.__doc__ or "").strip().splitlines()]
    body = _yaml_lines(Config(), 0)
    # The top-level scalars (seed) come first, then a blank line before each section.
    return "\n".join([*header, "", *body]) + "\n"
