"""The motion-conditioned diffusion policy: model, training, server and client."""
