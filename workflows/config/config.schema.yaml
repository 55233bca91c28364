# Generated from pipeline/config.py by `python -m pipeline.config_schema`; do not edit by hand.
$schema: https://json-schema.org/draft/2020-12/schema
title: pipeline workflow configuration
description: Generated from pipeline/config.py by `python -m pipeline.config_schema`; do not edit.
type: object
additionalProperties: false
properties:
  datadir:
    type: string
    default: data
    description: Folder for generated worlds and runs.
  worlds:
    type: array
    items:
      type: string
      pattern: ^(home|commercial)-[0-9]+$
    default:
    - home-0
    description: Simulated worlds to generate and map (home-K, commercial-K).
  methods:
    type: object
    additionalProperties:
      oneOf:
      - type: string
        pattern: ^[a-z0-9-]+(\+[a-z0-9-]+)*$
      - type: object
        properties:
          preset:
            type: string
            pattern: ^[a-z0-9-]+(\+[a-z0-9-]+)*$
          set:
            type: object
            propertyNames:
              pattern: ^[a-z_]+\.[a-z_]+$
            additionalProperties:
              type:
              - number
              - string
              - boolean
        required:
        - preset
        additionalProperties: false
    default:
      ravel: fast
    description: 'Method name -> build preset (chain presets with ''+''), or {preset: P, set: {section.field: value}} for
      a variant of a preset (hyperparameter sensitivity).'
  images:
    type: string
    description: 'Nightly builds (workflows/nightly.smk): the plain photo folder to map.'
  run:
    type: string
    description: 'Nightly builds: the run directory every night''s build brings up to date.'
  nightly_preset:
    type: string
    pattern: ^[a-z0-9-]+(\+[a-z0-9-]+)*$
    default: fast
    description: 'Nightly builds: the build preset.'
  nightly_gc:
    type: boolean
    default: true
    description: 'Nightly builds: run `pipeline gc RUN` after each build (deletes removed images'' files).'
  conditions:
    type: array
    items:
      type: string
      enum:
      - clean
      - noise
    default:
    - clean
    description: 'Mapping conditions: clean images, or the paper''s +noise perturbations.'
  localize_conditions:
    type: array
    items:
      type: string
      enum:
      - clean
      - rotation
      - rot+gauss
      - rot+poisson
      - rot+crop
    default:
    - clean
    description: Query-stream perturbations for localization replay.
  localize_methods:
    type: array
    items:
      type: string
    default:
    - bpl
    description: Localization methods (bpl and baselines) replayed on every stream.
  localize_jobs:
    type: string
    enum:
    - method
    - stream
    default: method
    description: 'Snakemake jobs per localization replay: method = one per stream, query condition and method (each a `pipeline
      localize` a user can rerun), stream = one per stream and query condition replaying all its methods in one process (for
      benchmarks with thousands of short replays).'
  map_jobs:
    type: string
    enum:
    - stage
    - run
    default: stage
    description: 'Snakemake jobs per map: stage = one per stage (each a `build --until STAGE` a user can rerun), run = one
      per map (all stages in one process; for benchmarks with hundreds of maps).'
  noise_worlds:
    type: array
    items:
      type: string
      pattern: ^(home|commercial)-[0-9]+$
    description: 'Worlds mapped under the +noise condition (default: every world).'
  replay_streams:
    type: array
    items:
      type: string
      enum:
      - stream
      - path
      - view
    default:
    - stream
    description: 'Query streams replayed: stream = the simulator''s continuous trajectories (sim.streams of them), path =
      node-path streams (paths.paths of them, the paper''s protocol), view = their map-view twins (the map''s own photo at
      each node: the paper''s perturbation protocol).'
  noise_methods:
    type: array
    items:
      type: string
    description: 'Methods (keys of methods) mapped under the +noise condition (default: every method).'
  localize_perturbed_worlds:
    type: array
    items:
      type: string
      pattern: ^(home|commercial)-[0-9]+$
    description: 'Worlds whose streams are replayed under the perturbed query conditions (default: every world).'
  localize_perturbed_methods:
    type: array
    items:
      type: string
    description: 'Localization methods replayed on perturbed query streams (default: localize_methods).'
  posed_collections:
    type: object
    additionalProperties:
      type: object
      properties:
        kind:
          type: string
          enum:
          - kitti
          - colmap
          - csv
        source:
          type: string
        images:
          type: string
      required:
      - kind
      - source
      additionalProperties: false
    default: {}
    description: 'Real posed collections mapped and evaluated with pose ground truth (`pipeline posegt`): name -> {kind: kitti|colmap|csv,
      source: folder or CSV, images: photos (colmap/csv)}.'
  replay_maps:
    type: array
    items:
      type: string
      pattern: ^(clean|noise)/[a-z0-9-]+$
    description: 'Maps the localization replay runs on, as CONDITION/METHOD (e.g. clean/ravel); default: every map of the
      benchmark.'
  navigate_episodes:
    type: integer
    default: 10
    minimum: 1
    description: 'Snakemake `navigate_all`: BASS episodes per map.'
  navigation:
    type: object
    additionalProperties: false
    description: 'Snakemake `navigation_report` (workflows/navigation.smk): the BASS navigation benchmark.'
    properties:
      episodes:
        type: integer
        minimum: 1
        default: 20
        description: Episodes per job.
      worlds:
        type: array
        items:
          type: string
          pattern: ^(home|commercial)-[0-9]+$
        description: 'Worlds of the main variants (default: worlds).'
      ablation_worlds:
        type: array
        items:
          type: string
          pattern: ^(home|commercial)-[0-9]+$
        description: 'Worlds of the ablations (default: the first world).'
      variants:
        type: object
        additionalProperties:
          type: object
        description: 'Main variants: name -> navigate.* fields (e.g. {controller: privileged}).'
      ablations:
        type: object
        additionalProperties:
          type: object
        description: 'Ablations: name -> navigate.* fields (e.g. {path_mode: hops}).'
      report:
        type: string
        default: navigation
        description: Report folder under reports_dir.
  report_name:
    type: string
    default: paper
    pattern: ^[a-z0-9-]+$
    description: 'Snakemake `paper` target: name of the report folder under reports_dir.'
  reports_dir:
    type: string
    default: reports
    description: Where reports are written.
  report_summary:
    type: string
    description: 'Snakemake `paper`: a Markdown file passed to `report --summary` (the report''s ''How this was produced''
      section); unset = the generated provenance only.'
  localization_summary:
    type: string
    description: 'Snakemake `localization_report`: the same as report_summary for the localization report.'
  build:
    type: object
    additionalProperties: false
    properties:
      preset:
        type: string
        default: paper
        description: name of the preset the values started from
        pattern: ^[a-z0-9-]+(\+[a-z0-9-]+)*$
      ingest:
        type: object
        additionalProperties: false
        properties:
          max_pixels:
            type: integer
            default: 100000000
            description: images with more pixels are rejected (decompression-bomb guard), px
          min_side:
            type: integer
            default: 16
            description: images with a smaller side are rejected, px
          follow_symlinks:
            type: boolean
            default: true
            description: follow symlinked files and folders (loops are detected and skipped)
        description: 'IngestConfig(*, max_pixels: ''int'' = 100000000, min_side: ''int'' = 16, follow_symlinks: ''bool'' =
          True)'
      features:
        type: object
        additionalProperties: false
        properties:
          extractor:
            type: string
            enum:
            - aliked
            - disk
            - sift
            - cv-sift
            default: aliked
            description: local feature type
          max_keypoints:
            type: integer
            default: 1024
            description: keypoints kept per image, count
          resize_long_side:
            type: integer
            default: 640
            description: larger images are shrunk to this long side, px (0 = original; never enlarged)
          detection_threshold:
            type: number
            default: 0.0
            description: ALIKED/DISK score threshold (0 = keep top max_keypoints)
          device:
            type: string
            default: cpu
            description: torch device for the learned extractors
          workers:
            type: integer
            default: 1
            description: extraction processes on a local Dask cluster (1 = this process); build --scheduler uses that cluster's
              workers instead
        description: 'FeaturesConfig(*, extractor: ''Extractor'' = <Extractor.ALIKED: ''aliked''>, max_keypoints: ''int''
          = 1024, resize_long_side: ''int'' = 640, detection_threshold: ''float'' = 0.0, device: ''str'' = ''cpu'', workers:
          ''int'' = 1)'
      descriptors:
        type: object
        additionalProperties: false
        properties:
          encoder:
            type: string
            enum:
            - vlad
            - checkpoint
            - cnn-gem
            default: vlad
            description: global descriptor type
          vocabulary_size:
            type: integer
            default: 64
            description: 'VLAD clusters (faiss k-means), count (docs/localization.md: 64 vs 32)'
          kmeans_iterations:
            type: integer
            default: 20
            description: faiss k-means iterations
          kmeans_max_points:
            type: integer
            default: 200000
            description: local descriptors sampled to fit the vocabulary, count
          pca_dim:
            type: integer
            default: 0
            description: 'PCA-whitened output dimension (0 = no PCA: 8192-D VLAD), dims'
          pca_max_images:
            type: integer
            default: 20000
            description: PCA-whitening is fitted on at most this many images (seeded sample above), count
          seed:
            type: integer
            default: 0
            description: seed for sampling and k-means
          checkpoint:
            type: string
            default: ''
            description: path of a user VPR checkpoint (encoder = checkpoint)
          cnn_arch:
            type: string
            default: resnet18
            description: torchvision architecture (encoder = cnn-gem)
          image_size:
            type: integer
            default: 320
            description: input size of CNN/checkpoint encoders, px (long side)
        description: 'DescriptorsConfig(*, encoder: ''Encoder'' = <Encoder.VLAD: ''vlad''>, vocabulary_size: ''int'' = 64,
          kmeans_iterations: ''int'' = 20, kmeans_max_points: ''int'' = 200000, pca_dim: ''int'' = 0, pca_max_images: ''int''
          = 20000, seed: ''int'' = 0, checkpoint: ''str'' = '''', cnn_arch: ''str'' = ''resnet18'', image_size: ''int'' =
          320)'
      calibration:
        type: object
        additionalProperties: false
        properties:
          enabled:
            type: boolean
            default: true
            description: False = skip calibration and use the fallback values (ablation "w/o AVP")
          seed:
            type: integer
            default: 0
            description: seed of the random base anchor q0
          anchor:
            type: integer
            default: -1
            description: image_id of q0 (-1 = seeded random choice)
          fallback_tau:
            type: number
            default: 15.0
            description: inlier threshold when 2-means is degenerate (paper), inliers
          fallback_d_vpr:
            type: number
            default: 1.7
            description: retrieval radius when 2-means is degenerate (paper), L2 distance
          min_cluster_size:
            type: integer
            default: 2
            description: each 2-means cluster needs at least this many samples, count
          min_cluster_gap:
            type: number
            default: 2.0
            description: centroids closer than this many inliers count as degenerate
          cluster_space:
            type: string
            default: log
            description: 2-means on 'linear' inlier counts (paper) or on 'log' = log(1 + inliers)
          cluster_zeros:
            type: boolean
            default: true
            description: False = 2-means only on anchor pairs with >= 1 inlier (0-inlier pairs go to S_l)
          attempts:
            type: integer
            default: 3
            description: anchor pairs tried while 2-means is degenerate, each adding its samples to the pool (1 = the paper's
              one shot), count
          sample_above:
            type: integer
            default: 5000
            description: 'more ''ok'' images than this: each anchor is matched against a sample of sample_size images, not
              all (reports/bench/scale.md), count'
          sample_size:
            type: integer
            default: 1000
            description: 'M: images per anchor when sampled (x4 while 2-means is degenerate), count'
          sample_nearest:
            type: number
            default: 0.5
            description: share of the sample that is the anchor's nearest descriptors, fraction
          recompute_growth:
            type: number
            default: 2.0
            description: a RUN's kept calibration (and VLAD vocabulary) is recomputed once the accepted images reach this
              multiple of those it was computed on (0 = never), ratio
        description: 'CalibrationConfig(*, enabled: ''bool'' = True, seed: ''int'' = 0, anchor: ''int'' = -1, fallback_tau:
          ''float'' = 15.0, fallback_d_vpr: ''float'' = 1.7, min_cluster_size: ''int'' = 2, min_cluster_gap: ''float'' = 2.0,
          cluster_space: ''str'' = ''log'', cluster_zeros: ''bool'' = True, attempts: ''int'' = 3, sample_above: ''int'' =
          5000, sample_size: ''int'' = 1000, sample_nearest: ''float'' = 0.5, recompute_growth: ''float'' = 2.0)'
      retrieval:
        type: object
        additionalProperties: false
        properties:
          mode:
            type: string
            enum:
            - radius
            - topk
            default: radius
            description: radius (RAVEL) or top-k (baselines)
          k:
            type: integer
            default: 20
            description: neighbours per image in top-k mode, count
          max_per_image:
            type: integer
            default: 8
            description: cap on radius neighbours per image (nearest first), count; bounds verification
          min_per_image:
            type: integer
            default: 2
            description: 'radius mode: the nearest neighbours always kept, even beyond d_VPR (0 = paper), count'
          index:
            type: string
            default: auto
          exact_max_images:
            type: integer
            default: 50000
            description: 'index = auto: exact search up to this many images (reports/bench/scale.md), count'
          approximate:
            type: string
            default: hnsw
            description: 'index = auto above exact_max_images: hnsw (IndexHNSWFlat, M 32) | ivf (IndexIVFFlat); hnsw had the
              higher recall at 10^5 and 10^6 (reports/bench/scale.md)'
          ivf_nlist:
            type: integer
            default: 0
            description: IVF inverted lists (0 = 4 sqrt(N)), count
          ivf_nprobe:
            type: integer
            default: 16
            description: IVF lists searched per query (recall vs time, reports/bench/scale.md), count
          hnsw_ef_search:
            type: integer
            default: 0
            description: HNSW candidates kept while searching (0 = max(64, 2 x neighbours asked)), count
          hnsw_ef_construction:
            type: integer
            default: 40
            description: HNSW candidates kept while building the graph (faiss' default), count
          recall_sample:
            type: integer
            default: 1000
            description: 'approximate index: images also searched exactly to measure and log its recall, count'
          seed:
            type: integer
            default: 0
            description: seed of the IVF training sample / k-means and of the recall sample
          radius_scale:
            type: number
            default: 1.0
            description: multiplies the calibrated d_VPR (sensitivity studies)
          exhaustive_below:
            type: integer
            default: 20
            description: 'radius mode: fewer ok images than this verify every pair (0 = never), count'
          bridge_k:
            type: integer
            default: 0
            description: 'second pass when the map falls apart (stage bridge): every image outside the largest component is
              verified against its bridge_k nearest descriptors in other components, then the map is pruned again (0 = off;
              docs/real.md), count'
          bridge_rounds:
            type: integer
            default: 1
            description: bridge passes at most, each from the pieces still apart (bridge_k > 0), count
        description: 'RetrievalConfig(*, mode: ''RetrievalMode'' = <RetrievalMode.RADIUS: ''radius''>, k: ''int'' = 20, max_per_image:
          ''int'' = 8, min_per_image: ''int'' = 2, index: ''str'' = ''auto'', exact_max_images: ''int'' = 50000, approximate:
          ''str'' = ''hnsw'', ivf_nlist: ''int'' = 0, ivf_nprobe: ''int'' = 16, hnsw_ef_search: ''int'' = 0, hnsw_ef_construction:
          ''int'' = 40, recall_sample: ''int'' = 1000, seed: ''int'' = 0, radius_scale: ''float'' = 1.0, exhaustive_below:
          ''int'' = 20, bridge_k: ''int'' = 0, bridge_rounds: ''int'' = 1)'
      verify:
        type: object
        additionalProperties: false
        properties:
          enabled:
            type: boolean
            default: true
            description: False = keep retrieval candidates unverified (Top-k ANN baseline)
          matcher:
            type: string
            enum:
            - lightglue
            - mnn
            default: lightglue
            description: local matcher
          ransac:
            type: string
            enum:
            - magsac
            - colmap
            default: magsac
            description: robust two-view model estimator
          ransac_threshold_px:
            type: number
            default: 1.5
            description: epipolar inlier threshold at feature resolution, px
          ransac_confidence:
            type: number
            default: 0.999
            description: RANSAC confidence
          ransac_max_iters:
            type: integer
            default: 10000
            description: RANSAC iterations cap
          mnn_max_ratio:
            type: number
            default: 0.9
            description: Lowe ratio test for MNN (1.0 = off); 0.9 removes repeated-texture matches
          min_matches:
            type: integer
            default: 8
            description: fewer tentative matches than this -> 0 inliers, count
          chunk_size:
            type: integer
            default: 64
            description: pairs per Dask task / resumable chunk, count
          workers:
            type: integer
            default: 2
            description: local Dask workers (processes)
          scheduler:
            type: string
            default: ''
            description: dask.distributed scheduler address ("" = local cluster)
        description: 'VerifyConfig(*, enabled: ''bool'' = True, matcher: ''Matcher'' = <Matcher.LIGHTGLUE: ''lightglue''>,
          ransac: ''Ransac'' = <Ransac.MAGSAC: ''magsac''>, ransac_threshold_px: ''float'' = 1.5, ransac_confidence: ''float''
          = 0.999, ransac_max_iters: ''int'' = 10000, mnn_max_ratio: ''float'' = 0.9, min_matches: ''int'' = 8, chunk_size:
          ''int'' = 64, workers: ''int'' = 2, scheduler: ''str'' = '''')'
      graph:
        type: object
        additionalProperties: false
        properties:
          fixed_tau:
            type: number
            default: -1.0
            description: '>= 0 overrides the calibrated tau (ablations), inliers'
          msf:
            type: boolean
            default: true
            description: False = keep every edge above tau (ablation "w/o MSF")
          loop_rule:
            type: string
            enum:
            - factor
            - kmeans
            - none
            default: factor
            description: strong-loop reinsertion rule
          tau_add_factor:
            type: number
            default: 1.5
            description: tau_add = factor * tau (loop_rule = factor)
          kmeans_k:
            type: integer
            default: 10
            description: clusters of edge weights (loop_rule = kmeans)
          kmeans_top:
            type: integer
            default: 2
            description: tau_add = min weight in this many highest-centroid clusters
          seed:
            type: integer
            default: 0
            description: k-means seed
        description: 'GraphConfig(*, fixed_tau: ''float'' = -1.0, msf: ''bool'' = True, loop_rule: ''LoopRule'' = <LoopRule.FACTOR:
          ''factor''>, tau_add_factor: ''float'' = 1.5, kmeans_k: ''int'' = 10, kmeans_top: ''int'' = 2, seed: ''int'' = 0)'
      export:
        type: object
        additionalProperties: false
        properties:
          enabled:
            type: boolean
            default: true
            description: write RUN/colmap/database.db for SfM
          camera_model:
            type: string
            default: SIMPLE_RADIAL
            description: COLMAP camera model for images without known intrinsics
          pairs:
            type: string
            enum:
            - edges
            - above_tau
            - verified
            default: verified
            description: 'pairs given to SfM: edges | above_tau | verified (docs/real.md)'
          min_inliers:
            type: integer
            default: 15
            description: 'pairs = verified: fewer inliers are left out (COLMAP''s own min_num_inliers), count'
          exif_focal:
            type: boolean
            default: true
            description: focal from EXIF (35 mm equivalent or focal plane) as COLMAP's prior when present
        description: 'ExportConfig(*, enabled: ''bool'' = True, camera_model: ''str'' = ''SIMPLE_RADIAL'', pairs: ''ExportPairs''
          = <ExportPairs.VERIFIED: ''verified''>, min_inliers: ''int'' = 15, exif_focal: ''bool'' = True)'
    description: 'Mapping (RAVEL) settings: fields of pipeline.config.BuildConfig, on top of the preset.'
  sim:
    type: object
    additionalProperties: false
    properties:
      width:
        type: integer
        default: 640
        description: rendered image width, px
      height:
        type: integer
        default: 360
        description: rendered image height, px
      hfov_deg:
        type: number
        default: 121.04
        description: horizontal field of view (paper), degrees
      scale:
        type: number
        default: 1.0
        description: world size factor (< 1 for small test worlds)
      images_per_node:
        type: integer
        default: 2
        description: 'views sampled per node out of the K headings (paper: 2)'
      headings:
        type: integer
        default: 6
        description: K headings at 360/K degrees around the tangent
      streams:
        type: integer
        default: 3
        description: recorded trajectories per world, count
      stream_frames:
        type: integer
        default: 200
        description: frames per recorded trajectory, count
      seed:
        type: integer
        default: -1
        description: world seed (-1 = the scene's default seed)
      views:
        type: string
        default: tangent
        description: 'which headings get images: tangent (k=0 and k=K/2) | random (seeded choice)'
      stream_dt_s:
        type: number
        default: 0.2
        description: time between stream frames, s
      robot_radius_m:
        type: number
        default: 0.2
        description: obstacle inflation of the ground-truth skeleton, m
      jpeg_quality:
        type: integer
        default: 92
        description: JPEG quality of the written images (0-100)
      figures:
        type: boolean
        default: true
        description: write floorplan.png and contact_sheet.png into the dataset
      surface_detail:
        type: number
        default: 0.3
        description: amplitude of the non-periodic surface wear on every albedo (0 = off, sim-1 look)
      clutter:
        type: number
        default: 0.0
        description: share of 1.2-2.4 m wall slots in corridors and halls that hold an item (cabinet, radiator, plant, blade
          sign, pilaster); 0 = none (the benchmark worlds)
    description: Simulated worlds (pipeline.config.SimConfig).
  paths:
    type: object
    additionalProperties: false
    properties:
      paths:
        type: integer
        default: 5
        description: 'paths per world (paper: five random paths per environment)'
      nodes:
        type: integer
        default: 20
        description: 'nodes visited per path (paper: 976 nodes over 10 scenes x 5 paths, ~20)'
      min_goal_m:
        type: number
        default: 4.0
        description: each leg goes to a random node at least this far (geodesic), m
      jitter_m:
        type: number
        default: 0.1
        description: 'position error of the robot at a node: uniform in a disc, m'
      jitter_yaw_deg:
        type: number
        default: 5.0
        description: 'heading error around the direction of travel: std, clipped at 3 std, deg'
      dt_s:
        type: number
        default: 1.0
        description: time between two visited nodes (recorded in frames.t), s
      seed:
        type: integer
        default: 0
        description: seed of the routes and the jitter
      views:
        type: boolean
        default: true
        description: 'also write viewNN: the same routes with each node''s own mapping photo as the query (the paper''s perturbation
          protocol)'
    description: Node-path query streams (pipeline.config.PathsConfig).
  localize:
    type: object
    additionalProperties: false
    properties:
      hops:
        type: integer
        default: 3
        description: K of the multi-hop transition sum_{m=0..K} A^m
      jump:
        type: number
        default: 0.05
        description: prediction share re-drawn from the frame (a missing map edge, a kidnap; 0 = the paper)
      jump_spread:
        type: string
        default: uniform
        description: 'uniform (eps / N) | likelihood (by the frame''s likelihood: sensor resetting)'
      lambda_mode:
        type: string
        default: fixed
        description: 'fixed (impl. details: lambda_fixed) | adaptive (appendix, ln(delta)/IQR95)'
      lambda_fixed:
        type: number
        default: 10.0
        description: 'lambda when fixed (impl. details: 10; main text: 5)'
      delta:
        type: number
        default: 5.0
        description: delta of the adaptive lambda
      distance:
        type: string
        default: l2sq
        description: l2sq (main text) | l2 (appendix wording)
      fusion:
        type: string
        default: piecewise
        description: piecewise (appendix) | entropy (main text w_p = 1 - H) | fixed
      fixed_w_p:
        type: number
        default: 0.5
        description: prediction weight when fusion = fixed
      shortlist:
        type: integer
        default: 0
        description: FAISS top-M likelihood shortlist (0 = exact over all vertices)
      shortlist_fill:
        type: string
        default: sample
        description: 'log-lik. outside the shortlist: sample (median sampled distance) | floor'
      floor_log_likelihood:
        type: number
        default: -50.0
        description: 'fill = floor: shortlist''s worst log-likelihood plus this'
      shortlist_index:
        type: string
        default: auto
        description: 'faiss shortlist index: flat | ivf (PCA-64) | hnsw | auto (ivf from 5000 vertices)'
      lambda_sample:
        type: integer
        default: 1024
        description: 'shortlist mode: seeded vertex sample for the adaptive-lambda quantiles, count'
      belief_support:
        type: integer
        default: 0
        description: 'shortlist mode: S explicit belief entries + a uniform rest (0 = dense belief), count'
      query_pyramid:
        type: integer
        default: 1
        description: 'query scales 2^(-k/2), k < this: each frame is also encoded shrunk (a nearer view); distance = min over
          scales (1 = off), count'
      verify_top:
        type: integer
        default: 0
        description: 'verified likelihood: the frame''s M nearest map vertices re-scored by geometric verification of local
          features (0 = off), count'
      verify_weight:
        type: number
        default: 100.0
        description: 'log-likelihood bonus of the best-verified vertex; others get weight * inliers / max(best, verify_min_inliers)
          (10 x lambda: the inliers, not the descriptor, rank the candidates; docs/localization.md)'
      verify_min_inliers:
        type: integer
        default: 15
        description: 'inlier count that earns a full bonus at least (fewer: a proportional share), count'
      verify_guided:
        type: integer
        default: 0
        description: 'verified likelihood, BPL only: also verify the G vertices the filter''s prediction ranks highest that
          the M nearest miss (0 = off), count'
      seed:
        type: integer
        default: 0
        description: seed of the query perturbations and of the lambda sample
    description: BPL localization (pipeline.config.LocalizeConfig).
  navigate:
    type: object
    additionalProperties: false
    properties:
      lookahead:
        type: integer
        default: 2
        description: 'Delta: subgoal index offset on the path'
      deviation_hops:
        type: integer
        default: 3
        description: 'D_thres: replan when the MAP node is this far from the subgoal'
      on_path_min_prob:
        type: number
        default: 0.05
        description: replan when the belief mass on the path drops below this
      success_prob:
        type: number
        default: 0.5
        description: success when the belief on the goal node exceeds this
      success_radius_m:
        type: number
        default: 1.0
        description: '... and the robot is within this geodesic distance of the goal image, m'
      stop_at_goal_view:
        type: boolean
        default: false
        description: also stop when the controller arrives at the goal's view (not the paper)
      goal_lock:
        type: boolean
        default: true
        description: a controller aligning at the goal's place keeps the goal as its target (up to one turn) and the episode
          ends when it arrives (False = the paper), whatever a replan says meanwhile
      confirm_goal_view:
        type: boolean
        default: true
        description: 'the belief''s stop waits while the controller still sees the goal''s view ahead, not yet reached (False
          = the paper: stop on the belief alone)'
      dt_s:
        type: number
        default: 0.5
        description: 'control period: one observation + belief update per step, s'
      max_speed_mps:
        type: number
        default: 0.5
        description: local controller top speed, m/s
      max_turn_radps:
        type: number
        default: 1.5
        description: local controller top turn rate, rad/s
      min_start_goal_m:
        type: number
        default: 2.0
        description: sampled episodes start at least this geodesic distance from the goal, m
      max_start_goal_m:
        type: number
        default: 8.0
        description: '... and at most this far, m'
      max_steps:
        type: integer
        default: 400
        description: hard cap on an episode's steps
      step_factor:
        type: number
        default: 3.0
        description: step limit = step_factor x geodesic / (max_speed_mps x dt_s) + step_slack
      step_slack:
        type: integer
        default: 40
        description: extra steps of the limit (turning in place, aligning), steps
      robot_radius_m:
        type: number
        default: 0.2
        description: collision radius, m
      seed:
        type: integer
        default: 0
        description: episode sampling seed
      path_mode:
        type: string
        default: widest
        description: 'global plan: widest (max-min W), hops (fewest edges) or inverse (min sum 1/W)'
      replan:
        type: boolean
        default: true
        description: 'replan on a deviation (False: ablation, keep the first plan)'
      off_path_hops:
        type: integer
        default: 0
        description: a MAP vertex this many hops from the plan still counts as on it (0 = the paper)
      replan_dwell:
        type: integer
        default: 1
        description: 'replan when a deviation persisted this many steps (1 = the paper: at once), steps'
      controller:
        type: string
        default: image
        description: 'local controller: image (feature matches) or privileged (true pose + geodesic)'
      localizer:
        type: string
        default: bpl
        description: 'belief inside the loop: bpl, vpr (single-frame, ablation) or oracle (true pose: a bound)'
      progress_ratchet:
        type: boolean
        default: false
      condition:
        type: string
        default: clean
        description: 'robot camera frames: clean or noise (the mapping +noise perturbation)'
      novel_goal_fraction:
        type: number
        default: 0.5
        description: share of episodes whose goal is a novel render at a free pose, not a map image
      kidnap_every:
        type: integer
        default: 4
        description: every k-th episode teleports the robot mid-run (0 = never)
      kidnap_after:
        type: number
        default: 0.3
        description: '... after this fraction of its nominal steps'
      control_noise_v:
        type: number
        default: 0.05
        description: 'privileged controller: std of the noise on v, m/s'
      control_noise_w:
        type: number
        default: 0.15
        description: 'privileged controller: std of the noise on omega, rad/s'
      min_matches:
        type: integer
        default: 15
        description: 'image controller: fewer inlier matches with the subgoal image = no overlap'
      turn_commit_rad:
        type: number
        default: 2.5
        description: 'image controller: a subgoal farther to the side (behind: its bearing''s sign is ill-conditioned) is
          turned to in one direction (0 = off), rad'
      no_path_patience:
        type: integer
        default: 10
        description: end the episode as 'unreachable' after this many steps without a path, steps
      lookaround_hops:
        type: integer
        default: 0
        description: turn once in place when a replan's path is this many hops longer than the episode's shortest plan so
          far (0 = off, the paper), hops
      lookaround_max:
        type: integer
        default: 2
        description: look-around turns per episode at most (lookaround_hops > 0), count
    description: BASS navigation (pipeline.config.NavigateConfig).
  evaluate:
    type: object
    additionalProperties: false
    properties:
      true_edge:
        type: string
        default: same-or-adjacent
        description: an image pair is a true edge when its nodes are equal or GT-adjacent
      pose_max_distance_m:
        type: number
        default: 3.0
        description: 'real data: pairs closer than this ...'
      pose_max_angle_deg:
        type: number
        default: 60.0
        description: '... and with viewing directions within this angle overlap'
    description: Evaluation (pipeline.config.EvaluateConfig).
  reconstruct:
    type: object
    additionalProperties: false
    properties:
      relaxed_init:
        type: boolean
        default: true
        description: map again with a relaxed initial pair when the default registers too few
      relaxed_below:
        type: number
        default: 0.5
        description: share of the database's images the largest default model must reach
      relaxed_min_tri_angle_deg:
        type: number
        default: 1.0
        description: init_min_tri_angle of the second try (COLMAP default 16), degrees
      relaxed_max_forward_motion:
        type: number
        default: 1.0
        description: init_max_forward_motion of the second try (COLMAP 0.95; 1 = off)
    description: SfM on the exported database (pipeline.config.ReconstructConfig).
