"""The motion-conditioned diffusion policy: model, training, server, client and evaluation."""
