def flat_to_model(f): pass
