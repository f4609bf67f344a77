# Built-in scenes: used when scenes/NAME/scene.yaml does not exist. Same keys as a scene.yaml.
demo:
  source: synthetic
  object: vase
  views: 40
  resolution: 256
  seed: 0
