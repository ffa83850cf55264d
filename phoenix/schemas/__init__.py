"""Pydantic request/response models shared by the services and their clients.

One module per service wire; `common` holds what they all use.
"""
