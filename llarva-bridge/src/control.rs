//! The control mode twice over: as the simulator runs it ([`llarva_sim::ControlMode`]) and as
//! an instruction writes it ([`llarva_prompt::ControlPhrase`], which also keeps any other
//! text a dataset holds). Neither crate depends on the other, so the conversion lives here.

use llarva_prompt::ControlPhrase;
use llarva_sim::ControlMode;

/// The phrase an instruction writes for a mode the simulator runs (`JointPosition` is
/// "absolute joint position").
///
/// ```
/// use llarva_bridge::control::phrase;
/// use llarva_sim::ControlMode;
///
/// assert_eq!(phrase(ControlMode::JointVelocity).to_string(), "joint velocity");
/// ```
pub fn phrase(mode: ControlMode) -> ControlPhrase {
    match mode {
        ControlMode::JointVelocity => ControlPhrase::JointVelocity,
        ControlMode::DeltaJointPosition => ControlPhrase::DeltaJointPosition,
        ControlMode::DeltaEndEffector => ControlPhrase::DeltaEndEffector,
        ControlMode::JointPosition => ControlPhrase::AbsoluteJointPosition,
        ControlMode::EndEffectorKeyframe => ControlPhrase::EndEffectorKeyframe,
    }
}

/// The simulator mode an instruction's phrase names, or `None` for a phrase the simulator
/// does not run (absolute end-effector poses, the release's bare "joint", any other text).
///
/// ```
/// use llarva_bridge::control::mode;
/// use llarva_prompt::ControlPhrase;
/// use llarva_sim::ControlMode;
///
/// assert_eq!(mode(&ControlPhrase::from_text("delta joint position")), Some(ControlMode::DeltaJointPosition));
/// assert_eq!(mode(&ControlPhrase::from_text("joint")), None);
/// ```
pub fn mode(phrase: &ControlPhrase) -> Option<ControlMode> {
    match phrase {
        ControlPhrase::JointVelocity => Some(ControlMode::JointVelocity),
        ControlPhrase::DeltaJointPosition => Some(ControlMode::DeltaJointPosition),
        ControlPhrase::DeltaEndEffector => Some(ControlMode::DeltaEndEffector),
        ControlPhrase::AbsoluteJointPosition => Some(ControlMode::JointPosition),
        ControlPhrase::EndEffectorKeyframe => Some(ControlMode::EndEffectorKeyframe),
        ControlPhrase::AbsoluteEndEffector | ControlPhrase::Other(_) => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_simulator_mode_round_trips_through_its_phrase_and_text() {
        for m in ControlMode::ALL {
            assert_eq!(mode(&phrase(m)), Some(m));
            let text = phrase(m).to_string();
            assert_eq!(mode(&ControlPhrase::from_text(&text)), Some(m), "{text}");
        }
    }
}
