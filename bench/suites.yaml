# Bench suites (python -m bench.run --suite quick|full). Scene names are built-in scenes
# (runner/builtin_scenes.yaml) or real-photo scenes defined under `real:`.
# sdf_iterations: null = the profile's default; a number = reduced budget, reported in the output.
quick:                             # ~80-100 min on 2 idle cores
  quality:                         # issue 15: six objects, three with thin parts, each beside the TSDF peer
    scenes: [demo, synth_column, synth_bust, synth_chair_gtposes, synth_creature_gtposes, synth_tower_gtposes]
    sdf_iterations: null           # the quick profile's default; the demo run is the ablation's full row
  ablation:
    scenes: [demo]
    rows: [no_wavelet, no_triplane]
    sdf_iterations: null
  peer:
    scenes: [demo]
    gt_depth_variant: false        # the gt-backend pipeline variant costs a full sdf fit; TSDF on GT depth is run
  crosscheck: [demo]
  real: []
  scale:
    object_scene: demo
    views: [20, 40]                # at fixed_resolution (the full suite adds 10 views)
    resolution: [128, 256]         # at fixed_views
    fixed_views: 40
    fixed_resolution: 256
    sdf_iterations: 100
    cached_rerun: true
full:
  quality: [synth_vase, synth_column, synth_bust, synth_totem, synth_urn, demo, demo_distractors,
            synth_chair_gtposes, synth_creature_gtposes, synth_tower_gtposes, synth_creature_sphere,
            mesh_armadillo, mesh_bunny, mesh_spot, mesh_armadillo_band]
  ablation:
    scenes: [synth_vase, synth_column, synth_bust, synth_totem]
    rows: [no_triplane, no_wavelet, single_scale_wavelet, no_unet, no_ce, no_depth, no_eikonal]
    sdf_iterations: null
  peer:
    scenes: [synth_vase, synth_column, synth_bust, synth_totem, synth_urn, demo_distractors,
             synth_chair_gtposes, synth_creature_gtposes, synth_tower_gtposes, mesh_armadillo, mesh_bunny, mesh_spot]
    gt_depth_variant: true
  crosscheck: [synth_vase, synth_column, synth_bust, synth_totem]
  masks: {scenes: [demo_distractors]}
  real: [fox_instant_ngp, strecha_fountain_p11, dtu_scan24_monosdf]
  scale:
    object_scene: demo
    views: [10, 20, 40]
    resolution: [128, 256, 512]
    sdf_iterations: 200
    cached_rerun: true

# does the wavelet branch help (the seed's central claim)? full vs no_wavelet at the quick profile's
# sdf budget, with two seeds to see the seed-to-seed spread; --rows no_depth,no_depth+no_wavelet asks
# whether the wavelet features only repeat what the depth loss already gives. Issue 16's variants:
# wavelet_lookup=pixel (the depth-aware pixel-aligned lookup instead of the splat) and
# wavelet_fine_res=256 (a fine splat level beside the paper's triplane). ~10 min per fit.
wavelet:
  ablation:
    scenes: [demo, synth_chair_gtposes]
    rows: [no_wavelet, wavelet_lookup=pixel, wavelet_fine_res=256]
    seeds: [0, 1]
    sdf_iterations: null

# issue 8: clean vs masked vs unmasked reconstruction of the distractor scene (GT poses), ~25 min
masks:
  masks: {scenes: [demo_distractors]}

# bench-only scenes of the built-in renderer, written at run time into runs/_bench/scenes/NAME/:
# `scene` keys (source: synthetic implied), mesh files copied from BENCH_DATA/<data> (`copy`; never
# into the repository), and with import_cameras the renderer's exact cameras as transforms.json
# (poses: import). Two layouts like the held-out scenes: 40 views over the whole sphere at 320 px
# with exact cameras, and 80 views at 512 px on an elevation band with SfM poses. The thin objects
# import their cameras: at 40 views of 256 px SfM registered 2 of 40 views of the chair (2026-12-15).
rendered:
  synth_chair_gtposes:
    scene: {object: chair, views: 40, resolution: 256, seed: 1}
    import_cameras: true
  synth_creature_gtposes:
    scene: {object: creature, views: 40, resolution: 256, seed: 1}
    import_cameras: true
  synth_tower_gtposes:
    scene: {object: tower, views: 40, resolution: 256, seed: 1}
    import_cameras: true
  synth_creature_sphere:
    scene: {object: creature, views: 40, resolution: 320, elevation: [-90, 90], seed: 1}
    import_cameras: true
  mesh_armadillo:
    data: mesh_armadillo
    copy: {armadillo.obj: armadillo.obj}
    scene: {mesh: armadillo.obj, up: y, views: 40, resolution: 320, elevation: [-90, 90], seed: 1}
    import_cameras: true
  mesh_bunny:
    data: mesh_stanford_bunny
    copy: {stanford-bunny.obj: bunny.obj}
    scene: {mesh: bunny.obj, up: y, views: 40, resolution: 320, elevation: [-90, 90], seed: 1}
    import_cameras: true
  mesh_spot:
    data: mesh_spot_textured
    copy: {cow.obj: cow.obj, cow.mtl: cow.mtl, cow_texture.png: cow_texture.png}
    scene: {mesh: cow.obj, up: y, views: 40, resolution: 320, elevation: [-90, 90], seed: 1}
    import_cameras: true
  mesh_armadillo_band:
    data: mesh_armadillo
    copy: {armadillo.obj: armadillo.obj}
    scene: {mesh: armadillo.obj, up: y, views: 80, resolution: 512, elevation: [-20, 75], seed: 1}
  mesh_bunny_band:
    data: mesh_stanford_bunny
    copy: {stanford-bunny.obj: bunny.obj}
    scene: {mesh: bunny.obj, up: y, views: 80, resolution: 512, elevation: [-20, 75], seed: 1}

# real photos: copied at run time from /work/shared/data (BENCH_DATA) into runs/_bench/scenes/NAME/
real:
  fox_instant_ngp:
    copy: {images: images, transforms.json: transforms.json}
    scene: {poses: import, cameras: transforms.json}
  strecha_fountain_p11:
    copy: {images: images, cameras.json: cameras.json}
    scene: {gt_cameras: cameras.json}   # SfM from the photos; the Strecha cameras give pose errors
  dtu_scan24_monosdf:
    copy: {"*_rgb.png": images, cameras.npz: cameras.npz}
    # DTU recipe: mesh faces that project outside a view's (dilated) mask are culled, as IDR/NeuS do
    scene: {poses: import, cameras: cameras.npz, params: {mesh: {cull_masks: "on", cull_dilate: 12, cull_share: 0.0}}}
  # issue 17's photos without masks (``data``: the folder under BENCH_DATA when it is not the name)
  dtu_scan24_nomask:
    data: dtu_scan24_monosdf
    copy: {"*_rgb.png": images, cameras.npz: cameras.npz}
    scene: {poses: import, cameras: cameras.npz, params: {masks: {background: none}}}   # NeuS w/o mask
  fox_512:
    data: fox_instant_ngp
    copy: {images: images, transforms.json: transforms.json}
    scene: {poses: import, cameras: transforms.json, params: {ingest: {max_size: 512}}}
  # the same with the sphere set by hand, as the README tells users to when sfm/figures/bounds.png cuts the
  # object (the automatic one cuts the fox's head off at the ears): the automatic centre moved up 0.35 r, r x 1.3
  fox_512_bounds:
    data: fox_instant_ngp
    copy: {images: images, transforms.json: transforms.json}
    scene: {poses: import, cameras: transforms.json, bounds: {center: [0.0268, -0.0613, 0.6813], radius: 2.5946},
            params: {ingest: {max_size: 512}}}
