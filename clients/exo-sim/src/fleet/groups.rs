//! Activity groups of the paper's Table III, and the one table that maps exo-sim activity names to
//! them.

use serde::Serialize;

/// An action group of the paper's online evaluation (Table III). Each group is wholly in or wholly
/// out of distribution by the labelling rule (walking or jogging is ID, everything else OOD).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Group {
    LevelWalking,
    InclineDecline,
    Jogging,
    Stairs,
    SlowOod,
    FastOod,
    /// A name the table does not know (a replayed dataset with other activities).
    Other,
}

impl Group {
    /// In the order of the paper's Table III.
    pub const ALL: [Group; 7] = [
        Group::LevelWalking,
        Group::InclineDecline,
        Group::Jogging,
        Group::Stairs,
        Group::SlowOod,
        Group::FastOod,
        Group::Other,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Group::LevelWalking => "level_walking",
            Group::InclineDecline => "incline_decline",
            Group::Jogging => "jogging",
            Group::Stairs => "stairs",
            Group::SlowOod => "slow_ood",
            Group::FastOod => "fast_ood",
            Group::Other => "other",
        }
    }

    /// The row title of Table III.
    pub fn title(self) -> &'static str {
        match self {
            Group::LevelWalking => "Level ground walking",
            Group::InclineDecline => "Incline and decline walking",
            Group::Jogging => "Jogging",
            Group::Stairs => "Stairs",
            Group::SlowOod => "Slow OOD tasks",
            Group::FastOod => "Fast OOD tasks",
            Group::Other => "Other",
        }
    }
}

/// Walking on a surface steeper than this (deg) is incline/decline walking.
pub const INCLINE_DEG: f64 = 1.0;

/// exo-sim activity name -> group. `walk` is level walking unless the surface is inclined (see
/// [`group_of`]). Slow OOD tasks are postures, seated and standing exercises and object handling;
/// fast OOD tasks are the impact, plyometric and agility tasks (jumps, skipping, curb, kicks).
pub const ACTIVITY_GROUPS: &[(&str, Group)] = &[
    ("walk", Group::LevelWalking),
    ("jog", Group::Jogging),
    ("stair_ascent", Group::Stairs),
    ("stair_descent", Group::Stairs),
    ("low_stair_ascent", Group::Stairs),
    ("low_stair_descent", Group::Stairs),
    ("standing", Group::SlowOod),
    ("sitting", Group::SlowOod),
    ("sit_to_stand", Group::SlowOod),
    ("stand_to_sit", Group::SlowOod),
    ("chair", Group::SlowOod),
    ("seated_foot_tapping", Group::SlowOod),
    ("seated_leg_swing", Group::SlowOod),
    ("squat", Group::SlowOod),
    ("lunge", Group::SlowOod),
    ("toe_raise", Group::SlowOod),
    ("weight_shift", Group::SlowOod),
    ("single_leg_stance", Group::SlowOod),
    ("hanging", Group::SlowOod),
    ("lying_down", Group::SlowOod),
    ("object_pickup", Group::SlowOod),
    ("pedal_bin", Group::SlowOod),
    ("backward_walk", Group::SlowOod),
    ("jump_in_place", Group::FastOod),
    ("jumping_jack", Group::FastOod),
    ("skipping", Group::FastOod),
    ("curb_step", Group::FastOod),
    ("kick", Group::FastOod),
    ("side_shuffle", Group::FastOod),
];

/// The group of a sample labelled `activity` on a surface of `incline_deg`.
pub fn group_of(activity: &str, incline_deg: f64) -> Group {
    let g = ACTIVITY_GROUPS
        .iter()
        .find(|(n, _)| *n == activity)
        .map_or(Group::Other, |(_, g)| *g);
    if g == Group::LevelWalking && incline_deg.abs() >= INCLINE_DEG {
        Group::InclineDecline
    } else {
        g
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Activity;

    #[test]
    fn every_generated_activity_has_a_group_matching_its_label() {
        for a in Activity::ALL {
            let g = group_of(a.name(), 0.0);
            assert_ne!(g, Group::Other, "{}", a.name());
            let id_group = matches!(g, Group::LevelWalking | Group::Jogging);
            assert_eq!(id_group, !a.is_ood(), "{}", a.name());
        }
        assert_eq!(group_of("walk", -6.0), Group::InclineDecline);
        assert_eq!(group_of("jog", 6.0), Group::Jogging);
        assert_eq!(group_of("cartwheel", 0.0), Group::Other);
    }
}
