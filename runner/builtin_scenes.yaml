# Built-in scenes: used when scenes/NAME/scene.yaml does not exist. Same keys as a scene.yaml.
# source: synthetic renders with stages/ingest/synthetic.py: object (vase | column | bust | totem | urn,
# solids of revolution and a head with carved relief; chair | creature | tower, with thin parts),
# or mesh: FILE (your own PLY/OBJ in the scene folder; up: its up axis, default y),
# views, resolution (px, square), seed, elevation ([lowest, highest] camera elevation in degrees,
# default [-5, 55]; [-90, 90] for the whole sphere), distractors (view-inconsistent people/horse
# clutter), background (black | white | sky | room; default sky with distractors, else black; room: the
# object stands on a wooden table inside a textured room, with no masks given to the pipeline; the GT
# mesh is the object plus the table top around it and the evaluator crops both meshes to the object's
# sphere, the gt index's eval_sphere; cameras must stay above the table top).
demo:
  source: synthetic
  object: vase
  views: 40
  resolution: 256
  seed: 0

# the synthetic bench suite (exact GT mesh, cameras, depth and masks)
synth_vase:
  source: synthetic
  object: vase
  views: 40
  resolution: 256
  seed: 1
synth_column:
  source: synthetic
  object: column
  views: 40
  resolution: 256
  seed: 1
synth_bust:
  source: synthetic
  object: bust
  views: 40
  resolution: 256
  seed: 1
synth_totem:
  source: synthetic
  object: totem
  views: 40
  resolution: 256
  seed: 1
synth_urn:
  source: synthetic
  object: urn
  views: 40
  resolution: 256
  seed: 1

# objects with thin parts (<= 2 % of the radius across): not solids of revolution
synth_chair:
  source: synthetic
  object: chair
  views: 40
  resolution: 256
  seed: 1
synth_creature:
  source: synthetic
  object: creature
  views: 40
  resolution: 256
  seed: 1
synth_tower:
  source: synthetic
  object: tower
  views: 40
  resolution: 256
  seed: 1

# the demo standing on a textured table inside a textured room: no black background, no masks, same cameras
demo_room:
  source: synthetic
  object: vase
  views: 40
  resolution: 256
  seed: 0
  background: room

# the demo with passers-by and a sky backdrop, for the masks stage
demo_distractors:
  source: synthetic
  object: vase
  views: 40
  resolution: 256
  seed: 0
  distractors: true
  background: sky
