"""The motion correction module (MCM): data, training, evaluation, server and client."""
