"""JSON Schemas of every artifact kind (``<kind>.schema.json``, language-neutral) and the payload
checks the runner applies after a stage (``payload.check_artifact``)."""
