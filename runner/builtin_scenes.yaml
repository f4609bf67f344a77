# Built-in scenes: used when scenes/NAME/scene.yaml does not exist. Same keys as a scene.yaml.
# source: synthetic renders with stages/ingest/synthetic.py: object (vase | column | bust | totem | urn),
# views, resolution (px, square), seed, distractors (view-inconsistent people/horse clutter),
# background (black | white | sky; default sky with distractors, else black).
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

# the demo with passers-by and a sky backdrop, for the masks stage
demo_distractors:
  source: synthetic
  object: vase
  views: 40
  resolution: 256
  seed: 0
  distractors: true
  background: sky
