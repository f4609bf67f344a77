# The mission's DAG. Each stage: the module that runs it, a one-line description, inputs wired to
# upstream outputs (`stage.output`, a trailing `?` marks an optional input), outputs typed by a
# schema in data_schemas/, default params (checked against the stage's frozen Params dataclass),
# and resources. `scene.dir` is the scene folder itself (scenes/NAME).
# Param precedence: Params defaults < stage params here < profile < scenes/NAME/scene.yaml params.
version: 1
default_profile: quick

stages:
  ingest:
    run: stages.ingest
    description: read the scene's photos (or render the built-in synthetic scene), fix orientation, downscale, collect GT
    inputs: {scene: scene.dir}
    outputs: {images: image_set, gt: gt, figures: figures}
    params: {max_size: 1024, min_images: 3}
    resources: {cpus: 2}

  sfm:
    run: stages.sfm
    description: camera poses by pycolmap SfM (or imported), undistortion, normalisation into the unit sphere
    inputs: {images: ingest.images, scene: scene.dir}
    outputs: {images: image_set, cameras: camera_set, points: point_cloud, figures: figures}
    params: {}
    resources: {cpus: 2}

  masks:
    run: stages.masks
    description: foreground masks (distractors, background, sky) and inpainted images
    inputs: {images: sfm.images, cameras: sfm.cameras, scene: scene.dir}
    outputs: {masks: mask_set, images: image_set, figures: figures}
    params: {}
    resources: {cpus: 2}

  depth:
    run: stages.depth
    description: per-view depth prior (multi-view plane sweep or an ONNX model), scale-aligned to SfM points
    inputs: {images: sfm.images, cameras: sfm.cameras, points: sfm.points, masks: "masks.masks?", gt: ingest.gt}
    outputs: {depth: depth_set, figures: figures}
    params: {}
    resources: {cpus: 2, gpu: 1}

  wavelet_ae:
    run: stages.wavelet_ae
    description: Haar wavelet autoencoder on depth at three scales; frozen features Z_wave per view
    inputs: {depth: depth.depth, images: sfm.images}
    outputs: {model: wavelet_model, features: wavelet_features, figures: figures}
    params: {}
    resources: {cpus: 2, gpu: 1}

  sdf:
    run: stages.sdf
    description: wavelet-conditioned triplane SDF fitted by NeuS volume rendering
    inputs: {images: sfm.images, cameras: sfm.cameras, depth: depth.depth, wavelet: wavelet_ae.features,
             masks: "masks.masks?", inpainted: "masks.images?"}
    outputs: {model: sdf_model, figures: figures}
    params: {}
    resources: {cpus: 2, gpu: 1}

  mesh:
    run: stages.mesh
    description: marching cubes of the SDF, cleanup, back to the input's world frame
    inputs: {model: sdf.model, cameras: sfm.cameras, masks: "masks.masks?"}
    outputs: {mesh: mesh, figures: figures}
    params: {}
    resources: {cpus: 2, gpu: 1}

  evaluate:
    run: stages.evaluate
    description: DTU Chamfer, Tanks-and-Temples F1, pose and depth errors against GT when it exists
    inputs: {gt: ingest.gt, mesh: "mesh.mesh?", cameras: "sfm.cameras?", depth: "depth.depth?", sdf: "sdf.model?",
             masks: "masks.masks?"}
    outputs: {metrics: metrics, figures: figures}
    params: {}
    resources: {cpus: 2}

  report:
    run: stages.report
    description: one self-contained HTML page with inputs, an interactive 3D view, figures, mesh renders, metrics and stage table
    inputs: {images: ingest.images, gt: ingest.gt, metrics: "evaluate.metrics?", mesh: "mesh.mesh?", cameras: "sfm.cameras?",
             points: "sfm.points?", sdf: "sdf.model?",
             fig_ingest: "ingest.figures?", fig_sfm: "sfm.figures?", fig_masks: "masks.figures?",
             fig_depth: "depth.figures?", fig_wavelet_ae: "wavelet_ae.figures?", fig_sdf: "sdf.figures?",
             fig_mesh: "mesh.figures?", fig_evaluate: "evaluate.figures?"}
    outputs: {report: report}
    params: {}
    resources: {cpus: 1}

profiles:
  quick: {}        # the Params defaults are the quick (2-core CPU) settings
  paper:           # the paper's sizes, for a GPU (not measured on this CPU machine)
    ingest: {max_size: 1600}
    sfm: {max_image_size: 3200, max_num_features: 8192}
    masks: {mv_side: 384, mv_planes: 64, mv_sources: 6, grabcut_iters: 8, person_min_height: 40, inpaint: fsr, figure_views: 8}
    depth: {num_planes: 64, num_sources: 7, best_k: 4, refine_iters: 3, refine_hypotheses: 7, plane_chunk: 16, figure_views: 8}
    wavelet_ae: {width: 64, enc_blocks: 2, dec_blocks: 2, steps: 20000, batch: 16, crop: 256, checkpoint_every: 500,
                 adv_weight: 0.05, adv_start: 10000}
    sdf: {iterations: 50000, rays: 1024, n_coarse: 64, n_importance: 64, n_extra: 16, eik_points: 1024, hidden: 256,
          sdf_layers: 4, color_hidden: 256, color_layers: 3, feature_dim: 256, unet_base: 32, wavelet_stride: 1,
          fine_levels: [128, 256, 512, 1024], fine_channels: 8, warm_steps: 5000, warm_points: 65536,
          tsdf_voxels: 512, patch_rays: 4096, heldout_scale: 1.0, checkpoint_every: 1000, threads: 0}
    mesh: {resolution: 1024, coarse_resolution: 128}
    evaluate: {spacing_rel: 0.002, icp_points: 50000, icp_iters: 30}
    report: {render_size: 512, thumbnails: 24}
