"""Configs of the radiance field, the fit and the object catalogue."""

from __future__ import annotations

import re
from dataclasses import dataclass

from fitngp.options import option

_DEVICE = re.compile(r"auto|cpu|cuda(:\d+)?")


@dataclass(frozen=True)
class FieldConfig:
    """The radiance field."""

    device: str = option("auto", "torch device: auto (CUDA when present), cpu, cuda, cuda:N")
    budget_s: float = option(600.0, "wall-clock cap of the whole field stage, s: training ends on max_steps "
                                    "(the budget); the cap ending it first is reported (report.json stopped_by: "
                                    "time_cap) and fails the step gate", gt=0)
    max_steps: int = option(800, "step budget of the global field (the same field on a fast or a busy machine)",
                            ge=1)
    local_steps: int = option(60, "step budget of each local field", ge=1)
    seed: int = option(0, "seed for determinism", ge=0)
    refine_poses: bool = option(True, "learn a per-frame SE(3) correction of the camera poses")
    threads: int = option(0, "torch CPU threads (0 = all cores)", ge=0)
    step_threads: int = option(1, "each global step's batch is rendered in this many parts at once, one per "
                                  "Python thread with field.threads torch threads each, the parts' gradients "
                                  "added in a fixed order (deterministic; not the field of 1, whose random "
                                  "stream differs). Unlike more torch threads, it stays fast beside a busy core "
                                  "(docs/field.md)", ge=1, le=8)
    # --- the global field: bounded to the scan's workspace above the table plane
    table_z: float = option(0.0, "table plane height in the base frame, m (rays end on it)", ge=-2, le=2)
    half_extent_xy: float = option(0.15, "half size of the field's box in x and y around the scan centre, m",
                                   gt=0.005, le=2)
    height: float = option(0.08, "height of the field's box above the table, m", gt=0.002, le=2)
    voxel_schedule: tuple[float, ...] = option(
        (0.004, 0.002), "coarse-to-fine density voxel sizes of the global field, m (first = start)")
    schedule_at: tuple[float, ...] = option(
        (0.0, 0.3), "fraction of the global field's budget at which each voxel size starts")
    colour_voxel_ratio: float = option(2.0, "colour grid voxel / density voxel", ge=1, le=8)
    colour_features: int = option(12, "features per colour voxel (decoded by a tiny view-dependent MLP)", ge=3)
    table_texel: float = option(0.0005, "texel of the table plane's 2D colour texture, m", gt=0)
    step_ratio: float = option(0.5, "ray-marching step / density voxel", gt=0.05, le=2)
    downscale: int = option(2, "train the global field on images downscaled by this factor (area average)", ge=1)
    batch_rays: int = option(4096, "rays per training step", ge=16)
    lr_density: float = option(0.1, "Adam learning rate of the density grid", gt=0)
    lr_colour: float = option(0.05, "Adam learning rate of the colour grid and table texture", gt=0)
    lr_mlp: float = option(2e-3, "Adam learning rate of the colour MLP", gt=0)
    density_scale: float = option(2000.0, "sigma = density_scale * softplus(raw), 1/m", gt=0)
    density_init: float = option(
        -6.0, "starting raw density of the grid: softplus(-6) * density_scale = 5/m, a box that starts transparent "
              "(-4, 36/m, starts as a fog that a mat-coloured scene never clears: docs/field.md)")
    occupancy_every: int = option(16, "steps between occupancy-grid updates (empty-space pruning)", ge=1)
    occupancy_threshold: float = option(0.01, "a cell stays occupied while its opacity per step exceeds this",
                                        gt=0, lt=1)
    warmup_steps: int = option(80, "steps before the first pruning and before pose refinement (from a transparent "
                                   "start, thin parts need ~80 steps to pass the occupancy threshold)", ge=0)
    early_prune_step: int = option(
        20, "a first, lenient pruning at this step, before the warm-up's end (0: none): until the first pruning "
            "every cell is occupied and a step costs ~8x a pruned one (docs/field.md)", ge=0)
    early_prune_floor_m: float = option(
        0.004, "until warmup_steps the cells this close to the table stay occupied: a washer or a nut 2 mm tall "
               "forms there more slowly than the table's texture paints it, and the lenient pruning at "
               "early_prune_step removed its cells for good (docs/field.md)", ge=0)
    early_prune_ratio: float = option(
        0.5, "until warmup_steps the pruning threshold is occupancy_threshold × this (the transparent start sits "
             "at the full threshold: a part still forming stays)", gt=0, le=1)
    lambda_distortion: float = option(
        0.0, "weight of the distortion loss on the normalised ray span (0: it hurt with the table plane)", ge=0)
    lambda_sparsity: float = option(0.001, "weight of the mean opacity per ray of the objects (clears fog)", ge=0)
    lambda_entropy: float = option(0.001, "weight of the binary entropy of each ray's object opacity", ge=0)
    lambda_tv: float = option(1e-4, "weight of total variation of the density (sampled voxels)", ge=0)
    holdout_every: int = option(10, "every N-th frame is held out for PSNR (0 = none)", ge=0)
    eval_every_steps: int = option(50, "steps between held-out evaluations (0: every "
                                       "eval_every_s seconds, which makes the guardrail depend on the machine)", ge=0)
    eval_every_s: float = option(15.0, "seconds between held-out evaluations when eval_every_steps is 0", gt=0)
    checkpoint_every_steps: int = option(200, "steps between the global field's periodic checkpoints, written at "
                                              "the first held-out evaluation this far past the last (a stop and "
                                              "the end always write one; 0: at every evaluation)", ge=0)
    voxel_grace_steps: int = option(60, "steps after a resolution change before the pose guardrail compares "
                                        "held-out PSNR again", ge=0)
    eval_downscale: int = option(4, "held-out views are rendered at this downscale of the full image", ge=1)
    # --- camera pose refinement and its guardrails
    lr_pose_translation: float = option(
        0.0, "Adam learning rate of the translation corrections, m (0: rotation only; measured on the sim "
             "scan, the translation went the wrong way and the surface error rose, docs/field.md)", ge=0)
    lr_pose_rotation: float = option(1.5e-3, "Adam learning rate of the rotation corrections, rad", gt=0)
    pose_start: float = option(0.05, "fraction of the budget before pose refinement starts", ge=0, lt=1)
    pose_only_window: tuple[float, float] = option(
        (0.0, 0.0), "fraction of the global budget in which only the poses learn, the field frozen (off)")
    pose_stop: float = option(0.85, "fraction of the budget after which poses are frozen", gt=0, le=1)
    max_pose_translation: float = option(0.010, "clamp of each frame's translation correction, m", gt=0)
    max_pose_rotation_deg: float = option(2.0, "clamp of each frame's rotation correction, deg", gt=0)
    per_frame_lr_scale: float = option(0.0, "per-frame corrections' learning rate / the shared one's (0: shared only)",
                                       ge=0)
    pose_align_at: tuple[float, ...] = option(
        (), "fractions of the global budget at which a pose alignment round runs (the field held still, every "
            "frame fitted on its own textured rays)")
    pose_align_iterations: int = option(30, "Adam iterations of a pose alignment round", ge=1)
    pose_align_rays: int = option(96, "rays per frame per iteration of a pose alignment round", ge=8)
    pose_align_lr_translation: float = option(2e-4, "starting learning rate of a round's translations, m", gt=0)
    pose_align_lr_rotation: float = option(1e-3, "starting learning rate of a round's rotations, rad", gt=0)
    appearance: bool = option(False, "learn each image's exposure and white balance (a gain and an offset per "
                                     "channel), so the density need not explain them")
    lr_appearance: float = option(1e-3, "Adam learning rate of the per-image exposure and white balance", gt=0)
    lambda_appearance: float = option(1e-3, "weight of the prior that keeps exposure corrections near zero", ge=0)
    holdout_align_iterations: int = option(
        20, "with per-frame refinement, Adam iterations that align each held-out view's pose before its PSNR is "
            "measured (its own error is random: neighbours cannot predict it)", ge=0)
    pose_accumulate: int = option(1, "training steps whose pose gradients add up before one pose update", ge=1)
    lambda_pose_prior: float = option(0.0, "weight of a Gaussian prior on the corrections (sigma = clamp / 3)",
                                      ge=0)
    rollback_psnr_drop: float = option(0.5, "roll back pose refinement when held-out PSNR drops this much, dB",
                                       gt=0)
    # --- quality gates: a field below them ends the job "failed" (exit 1), never "done"
    gate_min_psnr_db: float = option(18.0, "held-out PSNR the field must reach, dB (0: off)", ge=0)
    gate_min_step_fraction: float = option(
        0.5, "fraction of max_steps the global field must reach before the wall-clock cap (budget_s) stops it "
             "(0: off)", ge=0, le=1)
    gate_max_occupied: float = option(0.5, "largest fraction of the field's box left occupied (fog; 1: off)",
                                      gt=0, le=1)
    # --- local fields around proposals
    local_fields: bool = option(True, "train fine local fields around occupied clusters after the global field")
    local_voxel: float = option(0.0005, "density voxel of the local fields, m", gt=0)
    local_budget_fraction: float = option(0.45, "fraction of the budget spent on local fields", ge=0, lt=1)
    local_other_rays: float = option(0.25, "a local field trains on the rays that cross its object and this "
                                           "fraction of its box's other rays (table only; 1 = all)", gt=0, le=1)
    local_margin: float = option(0.006, "margin around each cluster for its local box, m", ge=0)
    max_local_fields: int = option(12, "at most this many local fields", ge=0)
    local_workers: int = option(0, "local fields trained at once, each on its own thread (0 = auto: on a CPU the "
                                   "cores over field.threads, one where threads is 0 = all cores, at most 4; on a "
                                   "GPU one; 1 = one after another). The same fields either way", ge=0)
    local_lambda_distortion: float = option(
        0.3, "weight of the distortion loss in the local fields (the global field's is lambda_distortion): it "
             "pulls each ray's weight onto one surface, so a part's density rises from clear to solid within "
             "a voxel or two instead of over ~3 mm, which the fitness's ±1 mm bands read (docs/field.md)", ge=0)
    max_local_box: float = option(0.09, "clusters whose local box would exceed this side, m, keep the global field",
                                  gt=0)
    # --- training while the scan runs (fitting/field/stream.py)
    stream: bool = option(False, "the job's field trains while the scan runs, taking each view as it lands "
                                 "(off: it starts after the scan, and the same seed gives the same field)")
    stream_min_views: int = option(24, "streaming: views on disk before training starts (with fewer, the table's "
                                       "texture explains a small part and its cells are pruned: "
                                       "docs/bench/speed/stream_job.md)", ge=2)
    stream_lead: float = option(0.75, "streaming: with k of n views in, training may run to this × max_steps × k/n "
                                      "steps (so every view gets the last 1 − this of the steps)", gt=0, le=1)
    stream_poll_steps: int = option(10, "streaming: look for new views every this many steps", ge=1)
    stream_align_iterations: int = option(
        20, "streaming, with per-frame refinement: Adam iterations aligning each late view's pose to the field "
            "before its rays train it (0: none)", ge=0)

    def check(self) -> None:
        if not _DEVICE.fullmatch(self.device):
            raise ValueError(f"device: got {self.device!r}; allowed: auto, cpu, cuda, cuda:N (N = a GPU index)")
        if not self.voxel_schedule:
            raise ValueError("voxel_schedule: needs at least one voxel size, m")
        for v in self.voxel_schedule:
            if v <= 0:
                raise ValueError(f"voxel_schedule: every voxel size must be > 0 m, got {v!r}")
        if len(self.schedule_at) != len(self.voxel_schedule):
            raise ValueError(f"schedule_at: needs one fraction per voxel_schedule entry ({len(self.voxel_schedule)}), "
                             f"got {len(self.schedule_at)}")
        for a, b in zip(self.schedule_at, self.schedule_at[1:]):
            if b < a:
                raise ValueError("schedule_at: the fractions must not decrease")
        for a in self.schedule_at:
            if not 0 <= a < 1:
                raise ValueError(f"schedule_at: each fraction must be in [0, 1), got {a!r}")


@dataclass(frozen=True)
class FitConfig:
    """The Fit-NGP fit."""

    hypotheses: int = option(216, "rotation hypotheses per proposal and model", ge=1)
    symmetric_hypotheses: bool = option(True, "thin each model's hypotheses by its symmetry to the same covering "
                                              "radius (216 -> 36 for a hex bolt, 16 for a nut; False: all of them)")
    resting_min_diameter_m: float = option(
        0.04, "a model at least this large also starts in its resting poses on the table, turned about the "
              "vertical in steps of resting_yaw_sweep_m at its rim (hypotheses.resting_hypotheses): the even "
              "set's 37° spacing is too coarse for a large part (0: every model; a large number: off)", ge=0)
    resting_yaw_sweep_m: float = option(0.005, "the resting hypotheses' turn step moves the model's rim this far, m",
                                        gt=0)
    resting_min_probability: float = option(0.02, "resting poses less likely than this (quasi-static, "
                                                  "trimesh.poses.compute_stable_poses) are not tried", ge=0, le=1)
    iterations: int = option(200, "Adam iterations", ge=1)
    lr_rotation: float = option(2.5e-2, "Adam learning rate on the rotation tangent", gt=0)
    lr_translation: float = option(1e-3, "Adam learning rate on the translation, m", gt=0)
    surface_points: int = option(1280, "surface samples per model", ge=16)
    beta: float = option(0.01, "occupancy s = 1 - exp(-exp(sigma) * beta) (paper); with our sigma in 1/m: "
                               "s = 1 - exp(-sigma * beta * beta_unit_m), see docs/fit.md", gt=0)
    beta_unit_m: float = option(0.1, "length of one unit of the paper's (instant-ngp, normalised) scene "
                                     "coordinates, m: beta * beta_unit_m is the occupancy length (1 mm)", gt=0)
    delta_s: float = option(0.0, "half-width of the surface band, m (0 = on the surface)", ge=0)
    delta_in: float = option(0.0, "the surface band is moved this far inside the model along the normal, m "
                                  "(0 = the paper's, on the surface)", ge=0)
    delta_n: float = option(0.005, "offset of the normal band beyond the surface band, m", gt=0)
    trained_field_bands: tuple[float, ...] = option(
        (0.001, 0.001), "(delta_in, delta_n) used for a trained radiance field (fitngp Field) instead of the "
                        "paper's: its surface is soft (s ~ 0.35 on the true surface), and the paper's bands "
                        "let a smaller model sink into the matter and win (docs/fit.md); empty = as configured")
    samples_per_band: int = option(1, "samples along the normal in each band (1: the paper's practice)", ge=1)
    use_normal_samples: bool = option(True, "ablation switch: samples along the normal")
    fast: bool = option(True, "analytic gradients, coarse-to-fine point counts and pruning (False: the plain "
                              "autograd fit with every point and hypothesis, as the probe measured)")
    voxel_m: float = option(0.0005, "voxel of the occupancy bake around each proposal, m", gt=0, le=0.0005)
    box_slack_m: float = option(0.006, "bake box margin beyond the model and the normal band, m", ge=0)
    coarse_points: tuple[int, ...] = option((128, 512), "points per band in the coarse stages (fast fit)")
    stage_iterations: tuple[float, ...] = option((0.25, 0.6), "fraction of iterations at which each coarse "
                                                             "stage ends (fast fit)")
    keep_fraction: tuple[float, ...] = option((0.25, 0.25), "fraction of each (proposal, model) group's "
                                                          "hypotheses kept at the end of each coarse stage")
    final_lr_scale: float = option(0.1, "fast fit: the last stage's learning rates anneal (cosine) to this "
                                        "fraction (1 = constant, as the paper)", gt=0, le=1)
    model_gap: float = option(0.3, "fast fit: at the first pruning, a model whose best fitness on a proposal "
                                   "trails the proposal's best by more than this is dropped there", gt=0)
    polish_voxel_m: float = option(0.00025, "fast fit: the fittest hypotheses are polished on a bake this fine, "
                                            "m (the 0.5 mm bake's smoothing moves a bolt's flat spin optimum "
                                            "by ~2°)", gt=0, le=0.0005)
    polish_iterations: int = option(40, "fast fit: polishing steps (0 = none)", ge=0)
    polish_keep: int = option(4, "fast fit: hypotheses of each (proposal, model) group that are polished", ge=1)
    polish_lr_scale: float = option(0.2, "fast fit: polishing learning rates as a fraction of lr_*", gt=0, le=1)
    polish_margin_m: float = option(0.001, "fast fit: the fine bake covers the polished hypotheses' band samples "
                                           "and this much more, m", gt=0)
    polish_gap: float = option(0.1, "fast fit: only (proposal, model) groups whose best fitness is within this of "
                                    "the proposal's best are polished (the others keep their best unpolished)", ge=0)
    spin_refine: bool = option(True, "refine each result's spin about its symmetry axis on the spin-sensitive "
                                     "surface only (fitting/spin.py; not for continuous symmetries)")
    spin_samples: int = option(40000, "surface samples drawn to find the spin-sensitive ones", ge=1000)
    spin_min_lever_m: float = option(0.0003, "a surface sample is spin-sensitive when |n . (e_z x p)| exceeds "
                                            "this, m (how far it moves along its normal per radian)", gt=0)
    spin_window_m: float = option(0.0012, "the spin refinement reads each point's edge within this distance "
                                          "along its normal, both ways, m", gt=0.0004, le=0.005)
    spin_min_found: float = option(0.6, "the spin is refined only where the field shows an edge at this "
                                        "fraction of the sensitive points (else it is not observable)", gt=0, le=1)
    spin_iterations: int = option(8, "Gauss-Newton steps of the spin refinement", ge=1, le=50)
    spin_field_points: int = option(2500, "the spin refinement reads the field at most at this many of the "
                                          "spin-sensitive points (an even subset)", ge=16)
    spin_search_deg: float = option(30.0, "the spin refinement turns a fit at most +-min(180/N, this) degrees", gt=0,
                                    le=180)
    spin_views: bool = option(True, "then read each result's spin from the captured views around its "
                                    "spin-sensitive surface, where the fit has them (fitting/spin_views.py)")
    spin_views_supersample: int = option(3, "rays per pixel side when the model's facets are ray cast into a "
                                            "view (2 loses a socket screw's 6 mm socket, docs/fit.md)", ge=1, le=6)
    spin_views_ramp: bool = option(False, "each label's colour in a view is a plane over the crop (a ramp: metal's "
                                          "shading across a face) instead of one colour")
    spin_views_ramp_ridge: float = option(0.1, "the ramp's slopes are damped by this × their label's own weight",
                                          ge=0)
    spin_views_shift_px: float = option(2.0, "the translation the views share moves the part at most this many "
                                             "pixels in any view (the fit's translation error, 0.3-0.9 mm)",
                                        ge=0, le=6)
    spin_views_min_visible: float = option(0.15, "a view is used where it sees this fraction of the "
                                                 "spin-sensitive surface", gt=0, le=1)
    spin_views_max: int = option(24, "at most this many views (those that see the most; 16 lost accuracy on the "
                                     "M8 fields, docs/fit.md)", ge=1)
    spin_views_min: int = option(3, "the spin is read from the views only where this many see it", ge=1)
    spin_views_coarse: int = option(8, "the coarse grid of spins is scored on this many of the views (those "
                                       "that see the most); the 1-degree steps on all", ge=1)
    spin_views_step_deg: float = option(5.0, "coarse grid of spins over the symmetry period, deg", gt=0, le=15)
    spin_views_window_deg: float = option(10.0, "where the field already read a part's spin, the views search only "
                                                "+- this about it (the whole period where the optimum is at its edge; "
                                                "0: always the whole period), deg", ge=0)
    spin_views_min_contrast: float = option(0.05, "the views' score must vary by this fraction of its minimum "
                                                  "over the period (else the spin is not observable there)", gt=0)
    views_model_margin: float = option(0.01, "where a result's runner-up is another model within this fitness "
                                             "margin, the captured views decide between them (0 = never)", ge=0)
    views_model_gain: float = option(0.03, "the views switch to the runner-up only where it explains them this "
                                           "fraction better (relative score)", ge=0, lt=1)
    views_flip_margin: float = option(0.05, "a part whose symmetry has no half-turn (a pulley, a knob, a bracket) "
                                           "is also scored turned over, where the field's fitness of that pose is "
                                           "within this margin of the result's; the captured views decide "
                                           "(0 = never)", ge=0)
    views_flip_gain: float = option(0.05, "the views turn a part over only where the turned pose explains them this "
                                          "fraction better (relative score)", ge=0, lt=1)
    settle_tilt_deg: float = option(30.0, "a part alone on the table, within this of one of its resting poses, is "
                                          "settled: turned onto that pose and lowered or raised until it touches "
                                          "the table (fitting/settle.py; 0: off)", ge=0, le=45)
    settle_max_m: float = option(0.003, "only a part whose lowest point is within this of the table plane is "
                                        "settled (higher: it rests on something else), m", gt=0)
    settle_gap_m: float = option(0.0015, "a part closer than this to another fitted part is not settled (it may "
                                         "lean on it), m", ge=0)
    residual_min_mm3: float = option(200.0, "a second pass fits the matter that the accepted parts leave in their "
                                            "clusters, where a cluster of it holds this much (a washer beside a "
                                            "nut; fitting/residual.py), mm^3; 0: off", ge=0)
    residual_min_fitness: float = option(0.6, "the second pass accepts a part at this fitness or more (the matter a "
                                              "part leaves is also its field's blur and shadow: a socket screw fitted "
                                              "there at 0.44-0.52 beside a bracket on the realistic suite's r5, the "
                                              "washer beside a nut at 0.93)", ge=0, le=1)
    split_seeds: int = option(4, "a cluster where the first pass accepted nothing is fitted again with its "
                                 "hypotheses started at the k-means centres of its matter as well, k = 2 … this "
                                 "(parts that touch, a part beside matter no model explains); there a part is "
                                 "accepted at residual_min_fitness or more, on its own fitness and clutter, "
                                 "not the cluster's volume or coverage (fitting/residual.py); 0 or 1: off",
                              ge=0, le=8)
    split_min_mm3: float = option(3000.0, "only clusters of at least this volume are fitted again that way, mm^3 "
                                          "(smaller ones hold one part at most)", ge=0)
    split_max_clusters: int = option(4, "at most this many of those clusters, the largest first: each costs every "
                                        "model at ten starts (50-270 s a scene on the realistic suite's 2 cores), "
                                        "and a foggy scan has many", ge=1)
    residual_gap_m: float = option(0.001, "an accepted part explains the matter inside it and within this of its "
                                           "surface (the field's blur), m", ge=0, le=0.01)
    prune: bool = option(True, "fast fit: prune hypotheses (and hopeless models) after each coarse stage")
    keep_min: int = option(8, "never prune a group below this many hypotheses", ge=1)
    chunk_points: int = option(2_000_000, "point lookups per evaluation chunk (memory bound)", ge=10_000)
    min_fitness: float = option(0.3, "a cluster whose best fitness is below this is reported, not fitted",
                                ge=-1, le=1)
    small_model_m: float = option(0.008, "a model whose diameter is under this needs small_min_fitness to be "
                                         "accepted (0: no such rule)", ge=0)
    small_min_fitness: float = option(
        0.45, "the fitness a small model needs: it covers few voxels of the field, so a speck of matter or a "
              "feature of a bigger part fits it nearly as well as the part (on the realistic suite, 13 of the 22 "
              "false results were M3 nuts at 0.31-0.54; the three true ones read 0.47-0.63)", ge=-1, le=1)
    max_volume_ratio: float = option(2.5, "a density cluster more than this × the volume of the models fitted in "
                                          "it is not explained by them (an unknown object): its fits are "
                                          "withdrawn and it is reported", gt=1)
    volume_blur_m: float = option(0.0005, "the field blurs a part's surface by about this much: for max_volume_ratio a "
                                       "model's volume counts grown by its surface area times this (a 2 mm "
                                       "washer's cluster is ~3x its volume), m", ge=0)
    min_coverage: float = option(0.6, "the parts accepted at a proposal must explain at least this fraction of the "
                                       "matter in its box (inside them or within clutter_gap_m of their surface), "
                                       "else they are withdrawn and the cluster is reported: a socket screw fitted "
                                       "to one end of a hex key (fitting/clutter.py; 0 = off)", ge=0, le=1)
    clutter_weight: float = option(1.0, "candidates are ranked by fitness − this × their clutter, the matter in the "
                                        "shell about the model that it does not explain (a small model sunk into a "
                                        "bigger part: fitting/clutter.py); 0 = by the fitness alone", ge=0)
    max_clutter: float = option(0.09, "a candidate whose clutter exceeds this is not accepted: it is sunk into "
                                      "something bigger, or sits in matter it does not explain (the right part "
                                      "read 0.01-0.06 on the realistic suite's fields); 1 = no limit", gt=0, le=1)
    clutter_beside_rounds: int = option(3, "touching parts fill each other's clutter shells: the selection runs "
                                           "again with the matter explained by the parts accepted beside a "
                                           "candidate left out of its clutter, up to this many rounds (0 = never)",
                                        ge=0)
    beside_volume_ratio: float = option(0.1, "clutter beside an accepted part: only for a candidate at least this × "
                                             "the part's volume (an M3 nut on an L bracket's face is not a part "
                                             "beside it: 0.01)", ge=0)
    beside_min_mm3: float = option(200.0, "clutter beside an accepted part: only for a model of at least this "
                                          "volume, mm³ (on the realistic suite's r4, M3 nuts, 51 mm³, went in "
                                          "pairs into specks of fog that way)", ge=0)
    clutter_margin_m: float = option(0.003, "clutter: the model's box grown by this, m", gt=0)
    clutter_gap_m: float = option(0.0015, "clutter: only points this far outside the model count (beyond a "
                                          "trained surface's own blur), m", gt=0)
    clutter_thin_m: float = option(0.0015, "a model thinner than this (its box's smallest side: a sheet-metal shim) "
                                          "counts no clutter over or under its outline, only beside it: the field "
                                          "thickens a thin plate's top face by 2-3 mm (a 1 mm steel shim on the "
                                          "realistic suite reads 3.5 mm thick), which is not another part (0 = off)",
                                   ge=0)
    clutter_plate_ratio: float = option(0.15, "a model whose oriented box's smallest side is under this × its "
                                              "middle side, where that is at least clutter_plate_min_m, is a plate "
                                              "as a thin one is: no clutter over its outline or in its holes, and "
                                              "the matter over its outline counts as its own for min_coverage (the "
                                              "realistic suite's 8 mm aluminium base plate read 0.22 there, 0.04 "
                                              "beside it); 0: off", ge=0, lt=1)
    clutter_plate_min_m: float = option(0.04, "the smallest middle side of a plate by clutter_plate_ratio, m (a "
                                              "20 mm washer is not one: sunk into a part's face, its shell is what "
                                              "gives it away)", ge=0)
    fallback_min_fitness: float = option(0.0, "a cluster left unexplained (nothing above min_fitness, or its fit "
                                              "withdrawn by max_volume_ratio) gets the fittest model whose volume "
                                              "matches the cluster's within max_volume_ratio, where its fitness "
                                              "reaches this (0 = off)", ge=0, le=1)
    nms_translation_m: float = option(0.002, "poses closer than this (and nms_rotation_deg) are the same", gt=0)
    nms_rotation_deg: float = option(10.0, "symmetry-aware rotation threshold of the same pose", gt=0)
    nms_overlap: float = option(0.5, "two objects whose centres are closer than this × the smaller "
                                     "diameter overlap: only the fitter one is kept", ge=0, le=2)
    seed: int = option(0, "seed of the surface samples", ge=0)
    device: str = option("auto", "torch device for the fit: auto (the density field's), cpu, cuda")
    gate_min_objects: int = option(1, "a job that fits fewer objects than this ends failed, not done (0: off)", ge=0)
    gate_min_explained: float = option(
        0.0, "fraction of the proposals a fitted object must explain (distractors are legitimately "
             "unexplained; 0: off)", ge=0, le=1)
    # detector-free proposals
    proposal_voxel_m: float = option(0.001, "voxel of the workspace density bake for proposals, m", gt=0)
    proposal_occupancy: float = option(0.5, "occupancy that counts as matter in the proposal bake", gt=0, lt=1)
    table_mask_m: float = option(-1.0, "for fields whose table is matter: surface points (with their normal "
                                       "samples) below the table plane + this are ignored, m; negative: off "
                                       "(fitngp fields model the table as a plane, not density)", ge=-1)
    table_clearance_m: float = option(0.0006, "matter this far above the table plane belongs to objects, m", ge=0)
    min_cluster_mm3: float = option(20.0, "clusters smaller than this are noise, mm^3", ge=0)
    max_float_m: float = option(0.01, "a cluster whose bottom is higher than this above the table has nothing "
                                      "under it (parts rest on the table or on a part they touch): a floater of "
                                      "the field, set aside, m (0: off)", ge=0)
    proposal_merge_m: float = option(0.0, "occupied cells closer than this are one cluster (a part whose field "
                                          "came out in fragments), m; 0: only touching cells", ge=0, le=0.05)
    cluster_seeds: int = option(0, "parts that touch are one cluster: the fit also starts the hypotheses of a "
                                   "model smaller than the cluster at the k-means centres of its matter, "
                                   "k = 2 … this (0 or 1: at the cluster's centre only; off: on the realistic "
                                   "suite's r2 it cost 3x the hypotheses and found less, docs/fit.md)", ge=0, le=8)
    seed_model_ratio: tuple[float, ...] = option(
        (0.25, 0.8), "a model starts at a cluster's seeds where its diameter lies between these × the cluster's "
                     "diagonal (parts that touch are of a size; a model much smaller than the cluster finds a face "
                     "of it to sit on anywhere)")
    seed_spacing: float = option(0.25, "of a cluster's seeds, a model takes only those farther than this × its "
                                       "diameter from the centre and from each other (closer ones end in the "
                                       "same optimum)", ge=0)
    search_half_xy_m: float = option(0.15, "half size of the proposal search box around the scan centre, m", gt=0)
    search_height_m: float = option(0.08, "height of the proposal search box above the table, m", gt=0)
    table_from_density: bool = option(True, "estimate the table plane from the density (near cell.table_z)")
    overlay_views: int = option(4, "captured views to draw the fitted silhouettes on (0 = none)", ge=0)
    # confidence (fitting/confidence.py, docs/fit.md "Confidence")
    confidence_weights: tuple[float, ...] = option(
        (-0.19, 0.92, -0.01, 0.61, 0.12, 0.27),
        "weights of the confidence's logistic model on (bias, margin / 0.01 capped at 5, fitness, spin observable, "
        "coverage, discriminating coverage); fitted on 44 simulated M8 results against the truth "
        "(bench/confidence_calibrate.py, docs/bench/confidence.md)")
    coverage_views: int = option(3, "views that must see a surface sample well for it to count as covered", ge=1)
    coverage_max_angle_deg: float = option(70.0, "a view sees a sample well within this angle of its normal, deg",
                                           gt=0, lt=90)
    coverage_max_mm_per_px: float = option(1.0, "a view sees a sample well where a pixel spans at most this, mm",
                                           gt=0)

    def check(self) -> None:
        if not _DEVICE.fullmatch(self.device):
            raise ValueError(f"device: got {self.device!r}; allowed: auto, cpu, cuda, cuda:N (N = a GPU index)")
        if len(self.confidence_weights) != 6:
            raise ValueError(f"confidence_weights: needs 6 numbers (bias, margin, fitness, spin, coverage, "
                             f"discriminating coverage), got {len(self.confidence_weights)}")
        r = self.seed_model_ratio
        if len(r) != 2 or not 0 <= r[0] < r[1]:
            raise ValueError(f"seed_model_ratio: needs two numbers 0 <= low < high (the model's diameter between "
                             f"low and high × the cluster's diagonal), got {list(r)}")



@dataclass(frozen=True)
class ObjectsConfig:
    """Which objects to look for."""

    catalogue: str = option("config/objects/m8.yaml", "object catalogue YAML (name, mesh, units, symmetry, count)")
