"""openpi's samplers re-run with last-layer features (and K samples) returned from the same call, for any
π0 / π0.5 / π0-FAST model; what differs per model kind is its adapter's (``kinds``)."""
