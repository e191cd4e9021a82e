"""Backbone weights from other frameworks, converted into Keras `.weights.h5` files."""
