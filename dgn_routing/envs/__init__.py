"""Thin adapters from the batched simulator to standard multi-agent env APIs."""
