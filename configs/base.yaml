# Gassidy base configuration: every key with its default (gassidy_core/config.py holds the
# ranges and is tested against this file, so the two cannot drift). Dataset configs say
# `inherit_from: base.yaml` and list only what differs. Override any key on the command
# line with `--set section.key=value`.

render:
  backend: auto          # auto (gsplat on CUDA, else the C++ CPU kernel) | cpu | reference | gsplat
  near_m: 0.01           # > 0; Gaussians closer to the camera than this (metres) are culled
  eps2d: 0.3             # >= 0; 2D low-pass dilation added to every projected covariance (px^2)
  background: [0.0, 0.0, 0.0]  # RGB behind the map, each in [0, 1]

loss:                    # lambda_a = lambda_lo + (lambda_up - lambda_lo) * invalid-depth fraction
  lambda_lo: 0.88        # [0, 1]; photometric weight when all depth is valid
  lambda_up: 0.95        # [0, 1], >= lambda_lo; photometric weight when no depth is valid

tracking:
  coarse_iters: 40       # >= 2; coarse-phase iterations K (background loss; yields the loss flows)
  fine_max_iters: 100    # >= 0; iteration cap of the fine phase
  fine_patience: 5       # >= 1; fine phase stops when its loss made no new minimum for this many iterations (keeps the minimum's pose)
  lr_rotation: 0.005     # > 0; Adam, per iteration (measured: recovers 3 cm / 2 deg, tests/test_tracking.py)
  lr_translation: 0.005  # > 0
  fine_lr_decay: 0.97    # (0, 1]; fine-phase learning rates shrink by this factor per iteration
  fine_lr_scale: 0.5     # > 0; fine-phase learning rates are the two above times this
  fine_warm_start: true   # fine phase: Adam goes on from the coarse phase's moments (a fresh Adam's first step is the full rate on every coordinate)
  motion_model: rotation  # where tracking starts: rotation (the last frame's rotation carried on about the
                         # camera's centre, the centre held) | constant_velocity (the last frame's motion
                         # repeated) | none (the previous pose); a last step above 10 cm / 10 deg is a
                         # failure, not a velocity
  feature_guess: false   # start from the camera motion that ORB features on pixels of no object give since the
                         # last tracked frame (PnP, RANSAC); the motion model's guess where they do not
  object_weight: equal   # fine phase: equal (the paper's L_B + sum_j L_O(j): each object's mean loss as much as
                         # the background's) | pixels (each object in use weighs as its pixels do: half the
                         # fine iterations on the real slices, but synthetic walking 2.33 cm against 1.04)
  coarse_pose: lowest    # lowest (the coarse iterate of the lowest background loss) | last (after the K-th step)
  exposure: true         # optimise a per-frame affine exposure correction (auto exposure), as MonoGS
  resolution_scale: 0.5  # (0, 1]; tracking renders at this fraction of the processing resolution
  depth_outlier_factor: 0.0  # >= 0; background pixels whose depth the map contradicts by more than this many
                         # times the frame's median disagreement lose their depth term (SplaTAM uses 10; 0 = none,
                         # the default: 10 cost fr1/rpy's static PSNR 3 dB, docs/experiments.md)
  centre_prior: 0.0      # >= 0; opt-in: the last camera centre (with feature_guess: the features') as a prior on the
                         # fine pose, per m^2 relative to the fine loss's level, fused with its curvature
                         # (docs/experiments.md; 0 = off)
  pyramid_levels: 1      # >= 1; tracking pyramid levels, each half the size of the one above: the coarse
                         # phase (the loss flows) runs on the coarsest, the fine phase on the finest

dynamics:
  theta: 0.999           # (0, 1); dynamic this frame when P(dynamic) > theta
  aic_rule: lower        # lower (lower AIC wins) | paper_literal (1 component when AIC_2 > 0, as the paper's §IV)
  static_frames_to_return: 3  # >= 1; consecutive static frames before an excluded object is used again
  gmm_max_components: 2  # 1 or 2; 1 = nothing is ever dynamic
  evidence: flows_and_depth  # flows (the paper: loss flows -> GMM -> theta alone) | flows_and_depth (depth at
                         # the coarse pose also decides: the frame free_space_gap back's, else the map's; see
                         # depth_conflict and flows_frames)
  depth_margin_m: 0.15   # > 0; an object's pixel observed nearer than the map's surface by more than this disagrees
  depth_conflict: 0.3    # [0, 1]; flows_and_depth: dynamic when more than this share of its pixels disagree
  flows_frames: 2        # >= 1; flows_and_depth: frames in a row the flows alone must call an object dynamic
                         # to exclude it (their verdicts on static furniture come one at a time, on walking
                         # people in runs); the depth evidence excludes at once
  filter: lifecycle      # lifecycle (the paper's table: new objects in use, out until 3 static frames) |
                         # evidence (each object's log-odds of moving, accumulated over its frames; a new
                         # object is undecided, out of tracking, until shown static: on trial, docs/experiments.md)
  evidence_decay: 0.7    # (0, 1]; evidence: the log-odds' decay per frame with evidence
  p_static: 0.3          # (0, 0.5); evidence: an object is used once its P(moving) is below this
  evidence_frames: 3     # >= 1; evidence: frames with evidence a new object needs before it is used
  depth_weight: 1.0      # >= 0; evidence: weight of the in-front-of-map share's vote
  flows_weight: 0.5      # >= 0; evidence: weight of the loss flows' vote, 2 P(dynamic) - 1
  free_space_gap: 10     # >= 0; the depth evidence compares each object with the frame this many frames back:
                         # its share of pixels where that frame saw through it, or saw it nearer
                         # (slam/free_space.py), stands in for the map's wherever that frame saw there;
                         # 0 = the map's depth only
  free_space_even: 0.15  # (0, 1); evidence: the free-space share that votes neither way
  free_space_tolerance: 0.0125  # [0, 0.1]; how far (share of the frame width; 2 px at 160x120) a pixel's landing in
                         # that frame may be off for the pose error: in free space only if it saw beyond it
                         # everywhere within reach (its nearest depth there), behind itself only beyond the farthest
  seed: 0                # GMM random seed

keyframes:
  iou_max: 0.8           # (0, 1]; keyframe when co-visibility IoU with the last keyframe < this
  oc_min: 0.2            # [0, 1]; ... and the overlap coefficient > this
  translation_frac: 0.08 # > 0; or when translation since the last keyframe > this * median depth
  max_gap: 30            # >= 1; or at least every this many frames
  max_uncovered: 0.1     # [0, 1]; or when more than this share of the pixels with depth shows no map (1 = off)

mapping:
  window_size: 8         # >= 1; keyframes optimised together
  iters: 40              # >= 0; mapping iterations per keyframe
  init_iters: 200        # >= 0; mapping iterations on the first frame
  downsample_first: 32   # >= 1; one in this many valid pixels of a 640x480 frame seeds the map (first frame);
                         # at other processing sizes the same number of Gaussians is seeded
  downsample_keyframe: 128  # >= 1; the same, for later keyframes
  opacity_prune: 0.05    # [0, 1); Gaussians below this opacity are removed
  scale_reg: 10.0        # >= 0; weight of the scale regulariser
  lr_means: 1.0e-4       # learning rates, all > 0
  lr_colors: 2.5e-3
  lr_opacity: 0.05
  lr_scales: 1.0e-3
  lr_rotations: 1.0e-3
  optimise_poses: false  # refine the window keyframes' poses and exposures with the map (oldest fixed)
  lr_pose_translation: 1.0e-3  # > 0; optimise_poses: per-iteration rate of a keyframe's translation (m)
  lr_pose_rotation: 1.0e-3     # > 0; the same for its rotation (rad)
  threaded: true         # map keyframes on their own thread while tracking goes on; no new keyframe until
                         # the last one's map is in
  join_frames: 2         # >= 1; threaded + slam.deterministic: a keyframe's map is taken exactly this many
                         # frames later (waiting for it if need be)
  seed_explained: false  # keyframes seed 1 in downsample_keyframe of all usable pixels, also where the map
                         # explains them already (the paper's reading); false: only where it does not
  explained_alpha: 0.95  # (0, 1]; a keyframe pixel is explained (no new Gaussian) when the map renders it more
                         # opaque than this and within 5 % of its depth
  max_density: 1.5       # >= 0; keyframes seed no pixel whose cell already holds this many times the first
                         # frame's density of Gaussians on the observed surface (bounded map); 0 = no limit
  init_fill: true        # after the first frame's fit, seed it again where its own map leaves it unexplained and
                         # not crowded (the keyframe rule, grid offset by half a step), and fit again; false = once
  fill_frames: false     # between keyframes, seed a tracked frame's pixels with depth, of no object, where the map
                         # renders nothing (unfitted until a keyframe's mapping sees them); false = keyframes only
  probation_downsample: 0  # >= 0; as downsample_first, for the probation copies of excluded objects;
                         # 0 = downsample_first (the first frame's density)
  reseed_excluded: true  # re-seed excluded objects at keyframes as probation Gaussians, so a stopped
                         # object can be judged static and return (false: none from dynamic pixels)
  carve_margin_m: 0.15   # >= 0; on keyframes remove Gaussians the sensor sees through (in front of every
                         # observed depth around their pixel by more than this, metres): ghosts; 0 = off
  prune_moved_on: true   # between keyframes, remove an excluded object's probation Gaussians as soon as it is
                         # judged dynamic again (ghosts where it was); false: on the next keyframe

slam:
  dynamic: true          # false = the static GS-SLAM-style baseline (no masks, lifecycle, pruning)
  deterministic: true    # the same result every run: seeded, mapping on a fixed thread count, threaded
                         # mapping joined at fixed frames; false: each keyframe's map is taken when ready
  threads: 0             # >= 0; OpenMP threads of tracking and mapping; 0 = auto: mapping fixed (all cores
                         # inline, half threaded), tracking on the cores other processes leave free

data:
  start: 0               # >= 0; first frame index
  stride: 1              # >= 1; every stride-th frame
  max_frames: 0          # >= 0; 0 = all
  width: 0               # >= 0; processing width in pixels, 0 = native
  height: 0              # >= 0; processing height in pixels, 0 = native
  depth_scale: 5000.0    # > 0; depth PNG units per metre (TUM and BONN: 5000)
  max_depth_m: 0.0       # >= 0; depth beyond this is invalid, 0 = no cap
  prefetch: 4            # >= 0; frames decoded ahead in a background thread, 0 = synchronous
