//! The MPC variants and every knob of `mpc.md`, defaults = the spec's (Akhtyamov study_10 weights,
//! `Robust` profile). TOML section `[mpc]`.

use serde::{Deserialize, Serialize};

/// The paper's MPC rows (Table III) plus the unconstrained debugging baseline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MpcVariant {
    /// ED-MPC-EDC: minimum distance R_safe as a hard constraint ("min dist. hard").
    EdHard,
    /// ED-MPC-AEDC: minimum distance softened by a bounded per-stage slack ("min dist. soft").
    EdSoft,
    /// ED-MPC-MDC: Mahalanobis (collision-probability) hard constraint ("min coll. prob. hard").
    MdHard,
    /// ED-MPC: the cost alone, no constraint (shows what the constraints buy).
    EdCost,
}

impl MpcVariant {
    pub const ALL: [MpcVariant; 4] = [MpcVariant::EdHard, MpcVariant::EdSoft, MpcVariant::MdHard, MpcVariant::EdCost];

    /// The CLI planner name (`--planner mpc-ed-hard`, …).
    pub fn name(self) -> &'static str {
        match self {
            MpcVariant::EdHard => "mpc-ed-hard",
            MpcVariant::EdSoft => "mpc-ed-soft",
            MpcVariant::MdHard => "mpc-md-hard",
            MpcVariant::EdCost => "mpc-ed-cost",
        }
    }

    /// The name in the Akhtyamov code and the paper's baselines paragraph.
    pub fn paper_name(self) -> &'static str {
        match self {
            MpcVariant::EdHard => "ED-MPC-EDC",
            MpcVariant::EdSoft => "ED-MPC-AEDC",
            MpcVariant::MdHard => "ED-MPC-MDC",
            MpcVariant::EdCost => "ED-MPC",
        }
    }

    /// Parses a CLI planner name, with or without the `mpc-` prefix.
    pub fn from_name(s: &str) -> Option<MpcVariant> {
        let s = s.strip_prefix("mpc-").unwrap_or(s);
        MpcVariant::ALL.into_iter().find(|v| &v.name()[4..] == s)
    }
}

impl std::str::FromStr for MpcVariant {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        MpcVariant::from_name(s).ok_or_else(|| {
            let names: Vec<&str> = MpcVariant::ALL.iter().map(|v| v.name()).collect();
            format!("unknown MPC variant `{s}`; expected one of {}", names.join(", "))
        })
    }
}

/// Fidelity profile (spec §7.3): our robust choices, or do-mpc's behaviour.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Profile {
    /// Pedestrian stages 1…K, shifted warm start, restart from braking, then brake.
    #[default]
    Robust,
    /// Stages 0…K−1 (stage 0 with the current positions), unshifted warm start, apply the
    /// returned iterate even when infeasible.
    Reference,
}

/// The prediction model inside the MPC.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Dynamics {
    /// The env's exact unicycle arc, so plan and plant agree.
    #[default]
    ExactArc,
    /// Forward Euler, as the reference code.
    Euler,
}

/// Normaliser N of the MD threshold τ = −2 ln(N·δ/V_s) (spec §6, open question 4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum MdNormaliser {
    /// sqrt(det(2πΣ)), the authors' DRL code.
    #[default]
    Det2PiSigma,
    /// sqrt(det(πΣ)), the paper's Eq. (15) as printed.
    PaperText,
    /// sqrt(2π·detΣ), the Akhtyamov code.
    AkhtyamovCode,
}

/// Which covariance the MD constraint reads at stage k (spec open question 5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum MdCovariance {
    /// The predictor's k-th output as is: the covariance of one 0.5 s displacement (the authors'
    /// DRL code). Its σ of 0.1–0.3 m gives clearances under the 1.3 m contact distance.
    #[default]
    PerStep,
    /// Ours: Σ_1 + … + Σ_k, the covariance of the predicted position itself (independent steps).
    Accumulated,
}

/// Normaliser D of the goal term ρ = ‖p − g‖/D (spec §5, open question 6).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum GoalNormaliser {
    /// ‖p_now − g‖, the paper's ‖p_0 − g‖ with p_0 the AV now.
    #[default]
    Current,
    /// ‖p_reset − g‖.
    EpisodeStart,
    /// ‖g‖: the reference code's never-assigned p_ref.
    WorldOrigin,
}

/// Cost weights of a hard-constraint (or unconstrained) variant. Q_a attaches to (v [m/s], ω [rad/s]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CostWeights {
    pub q_v: f64,
    pub q_omega: f64,
    /// Q_p on the normalised squared goal distance.
    pub q_goal: f64,
    /// Q_ED on 1/d² per visible pedestrian.
    pub q_ped: f64,
}

impl Default for CostWeights {
    fn default() -> Self {
        CostWeights { q_v: 1.0, q_omega: 1.0, q_goal: 1000.0, q_ped: 500.0 }
    }
}

/// Cost weights of the soft variant (AEDC): lighter control effort, a heavy slack.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SoftWeights {
    pub q_v: f64,
    pub q_omega: f64,
    pub q_goal: f64,
    pub q_ped: f64,
    /// w_s on the squared slack (m⁴).
    pub slack_weight: f64,
    /// Upper slack bound, m²; `None` = R_safe² − R_phys² so no physical overlap is allowed.
    pub slack_max: Option<f64>,
}

impl Default for SoftWeights {
    fn default() -> Self {
        SoftWeights { q_v: 0.005, q_omega: 0.005, q_goal: 1000.0, q_ped: 500.0, slack_weight: 1e5, slack_max: None }
    }
}

/// SLSQP settings (spec §7.1). There is no wall-clock limit: `max_eval` and the pre-filter bound it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SolverConfig {
    pub max_eval: usize,
    pub ftol_rel: f64,
    pub xtol_rel: f64,
    /// A point is accepted when every scaled constraint is ≤ this (the status code is not trusted).
    pub feasibility_tol: f64,
}

impl Default for SolverConfig {
    fn default() -> Self {
        SolverConfig { max_eval: 500, ftol_rel: 1e-8, xtol_rel: 1e-6, feasibility_tol: 1e-3 }
    }
}

/// Everything the MPC planners read. Radii, speed and heading bounds and dt come from the env
/// config, so the MPC and the plant never disagree.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MpcConfig {
    pub profile: Profile,
    pub dynamics: Dynamics,
    pub md_normaliser: MdNormaliser,
    pub md_covariance: MdCovariance,
    pub goal_normaliser: GoalNormaliser,
    /// Lower speed bound, m/s (0 as the reference code; −v_pref allows reverse like the policy).
    pub v_min: f64,
    /// Collision-probability threshold δ of the MD constraint (paper: 0.1).
    pub md_delta: f64,
    /// do-mpc's Δu weight on every control (slack included).
    pub delta_u_weight: f64,
    /// Drop (pedestrian, stage) constraints that no feasible plan can reach (exact).
    pub prefilter: bool,
    pub ed_hard: CostWeights,
    pub ed_soft: SoftWeights,
    pub md_hard: CostWeights,
    pub ed_cost: CostWeights,
    pub solver: SolverConfig,
}

impl Default for MpcConfig {
    fn default() -> Self {
        MpcConfig {
            profile: Profile::Robust,
            dynamics: Dynamics::ExactArc,
            md_normaliser: MdNormaliser::Det2PiSigma,
            md_covariance: MdCovariance::PerStep,
            goal_normaliser: GoalNormaliser::Current,
            v_min: 0.0,
            md_delta: 0.1,
            delta_u_weight: 0.01,
            prefilter: true,
            ed_hard: CostWeights::default(),
            ed_soft: SoftWeights::default(),
            md_hard: CostWeights::default(),
            ed_cost: CostWeights::default(),
            solver: SolverConfig::default(),
        }
    }
}

impl MpcConfig {
    /// The cost weights of `variant` as (q_v, q_ω, Q_p, Q_ED).
    pub fn weights(&self, variant: MpcVariant) -> CostWeights {
        match variant {
            MpcVariant::EdHard => self.ed_hard,
            MpcVariant::MdHard => self.md_hard,
            MpcVariant::EdCost => self.ed_cost,
            MpcVariant::EdSoft => {
                let s = &self.ed_soft;
                CostWeights { q_v: s.q_v, q_omega: s.q_omega, q_goal: s.q_goal, q_ped: s.q_ped }
            }
        }
    }

    /// Checks values that would make the NLP meaningless, naming the field.
    pub fn validate(&self) -> Result<(), String> {
        let s = &self.solver;
        if s.max_eval == 0 {
            return Err("mpc.solver.max_eval must be positive".into());
        }
        if s.feasibility_tol.is_nan() || s.feasibility_tol < 0.0 {
            return Err("mpc.solver.feasibility_tol must be ≥ 0".into());
        }
        if self.md_delta.is_nan() || self.md_delta <= 0.0 {
            return Err("mpc.md_delta must be positive".into());
        }
        if let Some(m) = self.ed_soft.slack_max
            && (m.is_nan() || m < 0.0)
        {
            return Err("mpc.ed_soft.slack_max must be ≥ 0".into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn variant_names_round_trip() {
        for v in MpcVariant::ALL {
            assert_eq!(v.name().parse::<MpcVariant>().unwrap(), v);
        }
        assert_eq!(MpcVariant::from_name("md-hard"), Some(MpcVariant::MdHard));
        assert!("mpc-foo".parse::<MpcVariant>().is_err());
    }

    #[test]
    fn toml_defaults_and_unknown_fields() {
        let c: MpcConfig = toml::from_str("").unwrap();
        assert_eq!(c, MpcConfig::default());
        let c: MpcConfig = toml::from_str("profile = \"reference\"\n[ed_soft]\nslack_weight = 10.0\n").unwrap();
        assert_eq!(c.profile, Profile::Reference);
        assert_eq!(c.ed_soft.slack_weight, 10.0);
        // the other soft weights keep the AEDC defaults, not the hard variants'
        assert_eq!(c.ed_soft.q_v, 0.005);
        assert!(toml::from_str::<MpcConfig>("q_goal = 1.0").is_err());
        assert!(toml::from_str::<MpcConfig>("[ed_hard]\nq_gaol = 1.0").is_err());
    }
}
