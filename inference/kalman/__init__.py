"""Batched linear-Gaussian Kalman filter, RTS smoother and backward sampler for OSP.

Where this sits in the paper
----------------------------
OSP (Anderson et al., "Off the Sidewalk Predictions", arXiv:2006.00962) models each
pedestrian with a latent *desired velocity* ``v_t`` that follows a random walk, a true
position ``x_t`` that integrates it, and a binary yielding indicator ``q_t``.  When
``q_t = 1`` (not yielding) the model is linear-Gaussian, so in Section III-C the
authors estimate the pedestrian-only parameters by Kalman smoothing the frames in which
no vehicle can interact with the pedestrian.  This module is that smoothing step.  It
knows nothing about vehicles: the *caller* decides which frames are interaction-free
and passes every other frame (a candidate vehicle is near, the detection is missing, or
the frame lies past the end of the track) as ``mask == False``.  A masked frame gets the
prediction step only, which is exactly marginalising its observation out.

The position-velocity model (per axis; x and y are independent and identical)
-----------------------------------------------------------------------------
State ``s_t = (x_t, v_t)``, time step ``dt`` (0.1 s in the OSP data)::

    x_t    = x_{t-1} + v_{t-1} dt                       (position integrates velocity)
    v_t    = v_{t-1} + w_t,        w_t ~ N(0, sigma_v^2) (sigma_v in m/s per step)
    xhat_t = x_t + e_t,            e_t ~ N(0, sigma_x^2) (only where mask[b, t])
    x_1 ~ N(xhat_first, 100 sigma_x^2),   v_1 ~ N(0, V0_SCALE^2)   (independent; osp_pyro.model.V0_SCALE = 2 m/s)

``xhat_first`` is the pedestrian's first *observed* position on that axis.  The prior
sits on the state at frame index 0 even when that frame is masked (then the filtered
moments of the leading masked frames already "know" ``xhat_first``: the anchor is not
causal).  Because the prior mean is read from the data, the log-likelihood reported is
``log p(observed xhat | prior)``, computed exactly.  When the first observed frame is
frame 0 it contributes ``log N(0; 0, 101 sigma_x^2)`` per axis, a constant that does not
depend on ``sigma_v`` and so does not bias :func:`fit_sigma_v`.

The anchored (velocity-only) model
----------------------------------
The importance sampler conditions on positions and works with finite-difference
velocities ``y_t = (xhat_{t+1} - xhat_t) / dt``.  Since ``x_{t+1} - x_t = v_t dt``
exactly, ``y_t = v_t + noise``, which we model as ``v_t = v_{t-1} + N(0, sigma_v^2)``,
``y_t = v_t + N(0, r^2)``, ``v_1 ~ N(0, V0_SCALE^2)``.  (The true differencing noise has
variance ``2 sigma_x^2 / dt^2`` and lag-one correlation -1/2; treating it as white is
the approximation this design makes.  See :func:`finite_difference_velocities`.)

One filter for both designs
---------------------------
Both are instances of :class:`LinearGaussianModel` (state dimension ``n``, transition
``F``, process noise ``Q``, a single observation row ``H`` and scalar noise variance
``R``), so there is one filter, one smoother and one backward sampler.  Observations
are scalar per axis, so the update divides by the innovation variance instead of
inverting a matrix.

Shapes: ``B`` pedestrians, ``T`` frames, ``2`` axes (x, y), ``n`` state dimension,
``S`` posterior samples.  The two axes are an extra batch dimension.  The loop over time
is in Python; everything else is vectorised.  Internally the recursions use a
time-major, batch-last layout (vectors ``[T, n, 2, B]``, matrices ``[T, n, n, 2, B]``) so
that each step is a handful of long contiguous elementwise ops and tiny GEMMs rather than
a batched matmul over millions of 2x2 matrices.  When ``Q``, ``R`` and the prior
covariance are the same for both axes (the usual case) the covariance recursion -- which
never depends on the data, only on the mask -- is run once and shared by the axes.

Each time step is a few dozen small, memory-bound ops: intra-op threading gains little on idle
cores and costs much when the cores are shared (OpenMP barriers), so callers doing many passes should
consider ``torch.set_num_threads(1)``; this module does not touch the global setting.

Modules (as dynamax's ``linear_gaussian_ssm``): ``model`` (the models and result types), ``algebra`` (the
batch-last small-matrix helpers), ``filter``, ``smoother`` (RTS, FFBS, backward gains / deviations), ``posterior``
(the q = 1 / gain-h proposal's pieces), ``em`` (sigma_v), ``classes`` (the scale classes' dense covariances and evidence).
"""
from inference.kalman.classes import class_covariance, class_log_evidence
from inference.kalman.em import fit_sigma_v
from inference.kalman.filter import kalman_filter, marginal_log_likelihood
from inference.kalman.model import (
                                    NUM_AXES,  # noqa: F401  (re-exported: kalman.NUM_AXES)
                                    FilterResult,
                                    LinearGaussianModel,
                                    SigmaVFit,
                                    SmootherResult,
                                    finite_difference_velocities,
                                    position_velocity_model,
                                    velocity_model,
)
from inference.kalman.posterior import VelocityPosterior, velocity_posterior
from inference.kalman.smoother import BackwardGains, backward_deviations, backward_gains, rts_smoother, sample_posterior

__all__ = [
    "LinearGaussianModel",
    "FilterResult",
    "SmootherResult",
    "SigmaVFit",
    "position_velocity_model",
    "velocity_model",
    "finite_difference_velocities",
    "kalman_filter",
    "marginal_log_likelihood",
    "rts_smoother",
    "sample_posterior",
    "BackwardGains",
    "backward_gains",
    "backward_deviations",
    "VelocityPosterior",
    "velocity_posterior",
    "fit_sigma_v",
    "class_covariance",
    "class_log_evidence",
]
