"""The adaptive reward of paper §3.5.1 (Table A1), as small pure functions.

r_lower = −(ω_e(E_ratio) · c_energy + ω_t(ρ_time) · c_time), with
ω_e = ω_e,min + (ω_e,max − ω_e,min) · exp(−κ_e · E_ratio) and
ω_t = ω_t,min + (ω_t,max − ω_t,min) / (1 + exp(−κ_t · (ρ_time − ρ_threshold))).
Task rewards and boundary penalties are terminal (P in the paper's R_i,K).
"""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, Field


class RewardConfig(BaseModel):
    """Weights of the adaptive reward; defaults are Table A1's, the terminal terms ours."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    adaptive: bool = True  # False: the H-SMDP ablation, static weights ω_e = ω_e,min, ω_t = ω_t,min
    omega_e_min: float = 1.0
    omega_e_max: float = 10.0
    kappa_e: float = 5.0
    omega_t_min: float = 1.0
    omega_t_max: float = 5.0
    kappa_t: float = 10.0
    rho_threshold: float = 0.6
    # The length of the paper's "single control period" for c_time, and the scale that
    # keeps running costs small beside the terminal task reward (both ours).
    control_period_s: float = Field(10.0, gt=0)
    cost_scale: float = Field(0.01, ge=0)
    # Chemical power that maps c_energy to 1 (about the fast-cruise draw of the default airframe).
    energy_power_ref_w: float = Field(400.0, gt=0)
    task_reward: float = 1.0  # per completed task, times 1 + priority_weight · (priority − 1)
    # 0: every task counts the same, as the completion rate does (the metric we are judged on).
    priority_weight: float = Field(0.0, ge=0)
    task_failed_penalty: float = 1.0  # aborted on a constraint (deadline breached while assigned)
    task_expired_penalty: float = 0.5  # nobody took it; shared by the team
    vehicle_lost_penalty: float = 10.0
    on_time_arrival_bonus: float = 0.2  # micro level: arrived at the task in time to serve it
    late_arrival_penalty: float = 0.5  # micro level: arrived too late to finish the service


def omega_energy(e_ratio: float, cfg: RewardConfig) -> float:
    """ω_e: grows as the battery empties (exponential decay in E_ratio)."""
    if not cfg.adaptive:
        return cfg.omega_e_min
    return cfg.omega_e_min + (cfg.omega_e_max - cfg.omega_e_min) * math.exp(-cfg.kappa_e * e_ratio)


def omega_time(rho_time: float, cfg: RewardConfig) -> float:
    """ω_t: a sigmoid of the used fraction of the deadline window, centred on ρ_threshold."""
    if not cfg.adaptive:
        return cfg.omega_t_min
    z = -cfg.kappa_t * (rho_time - cfg.rho_threshold)
    return cfg.omega_t_min + (cfg.omega_t_max - cfg.omega_t_min) / (1.0 + math.exp(z))


def running_cost(
    e_ratio: float, rho_time: float, drain_w: float, duration_s: float, gamma_per_s: float, cfg: RewardConfig
) -> float:
    """The discounted sum of r_lower over `duration_s` at constant draw: a negative number.

    Weights are taken at the start of the interval (they are functions of the state, not
    of the action, as §3.6 assumes); Σ_{k<τ} γ^k over control periods is summed in closed form."""
    if duration_s <= 0.0:
        return 0.0
    c_energy = min(drain_w / cfg.energy_power_ref_w, 1.0)
    per_period = omega_energy(e_ratio, cfg) * c_energy + omega_time(rho_time, cfg) * 1.0
    periods = duration_s / cfg.control_period_s
    g = gamma_per_s**cfg.control_period_s
    discounted_periods = periods if g >= 1.0 else (1.0 - g**periods) / (1.0 - g)
    return -cfg.cost_scale * per_period * discounted_periods
