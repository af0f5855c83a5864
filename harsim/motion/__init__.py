"""What the person does: the Motion type, the clip library, retargeting recordings, perturbations, physics (pushes, falls)."""
