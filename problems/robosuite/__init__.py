"""robosuite's Lift and Door under the operational-space controller (OSC_POSE)."""
