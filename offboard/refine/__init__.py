"""Structure refinement (the paper's, after the pose graph and the Gaussian adjustment): :mod:`.structure` refines one
submap's Gaussians against its keyframe images, :mod:`.densification` is the original 3DGS clone / split it can use,
:mod:`.flight` runs every submap of a flight as a task (:mod:`offboard.executor`) and builds the merged map."""
