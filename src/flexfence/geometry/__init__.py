"""Geometry: shapes, frames and transforms (pure functions on arrays)."""
