"""Brax environments (TripodWalk, TripodLeg, TripodTrack) — not built yet (issue #4)."""
