"""The inference lab: validation of the prediction routes against the model itself.

``prior`` (windows from the model's prior predictive), ``draws`` (a route's weighted posterior draws of the
latents), ``sbc`` (simulation-based calibration), ``evidence`` (log p(observed window) against a large reference).
"""
