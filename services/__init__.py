"""Phoenix services: each subpackage is one process (model, training, server); none imports another."""
