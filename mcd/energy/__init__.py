"""The energy terms of every fitting stage, as pure functions with one value per frame.

* :mod:`mcd.energy.robust` - Geman-McClure penalties;
* :mod:`mcd.energy.reprojection` - E_J, robust reprojection of model keypoints;
* :mod:`mcd.energy.priors` - E_theta (joint limits, neutral pull), E_alpha (hyper-bending), E_beta (shape);
* :mod:`mcd.energy.prior_sum` - the weighted sum of those priors that Stages 2, 3 and the baselines use;
* :mod:`mcd.energy.contact` - E_obs / E_un, robust per-frame means of body-to-scene contact residuals;
* :mod:`mcd.energy.penetration` - E_pen / E_rigid from a signed-distance grid, and the tangent-plane
  collision test of Stage 3;
* :mod:`mcd.energy.temporal` - temporal smoothness of translation, orientation and pose;
* :mod:`mcd.energy.weights` - ``EnergyWeights``, the weights Stages 2 and 3 share.

A stage sums the terms it needs into its objective and still reports per-frame losses.
"""
