"""MuJoCo simulation: arm, scene families, scripted experts, headless rendering, generation."""
