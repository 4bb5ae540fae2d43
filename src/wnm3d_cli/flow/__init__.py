"""Joint visual-action flow matching: schedule and weights, the L_WA loss, ODE and reverse-SDE samplers."""

from .loss import (FlowBatch, action_token_values, add_noise, drop_conditions, make_flow_batch, velocity_target,
                   video_frame_values, world_action_loss)
from .samplers import (JointTransition, SdeTrajectory, VelocityFn, draw_sde_noises, guided_velocity, joint_log_prob,
                       joint_sde_step, ode_sample, replay_log_prob, sde_log_prob, sde_mean_std, sde_sample, sde_step,
                       sigma_blocks_at)
from .schedule import (inference_sigmas, latent_frames_per_block, sample_block_indices, shift_sigma,
                       timestep_weights, train_sigma)

__all__ = [
    "FlowBatch", "JointTransition", "SdeTrajectory", "VelocityFn", "action_token_values", "add_noise",
    "draw_sde_noises", "drop_conditions", "guided_velocity", "inference_sigmas", "joint_log_prob",
    "joint_sde_step", "latent_frames_per_block", "make_flow_batch", "ode_sample", "replay_log_prob",
    "sample_block_indices", "sde_log_prob", "sde_mean_std", "sde_sample", "sde_step", "shift_sigma",
    "sigma_blocks_at", "timestep_weights", "train_sigma", "velocity_target", "video_frame_values",
    "world_action_loss",
]
