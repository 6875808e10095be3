//! The names of the job states (`prr.v1.JobState`): what prrctl prints and accepts, what the job
//! store stores and what the `prrd_jobs` metric's `state` label says. One table for all of them.
use crate::v1::JobState;

/// Every job state with its name, in the enum's order (`JOB_STATE_UNSPECIFIED` has none).
pub const NAMES: [(JobState, &str); 6] = [
    (JobState::Queued, "queued"),
    (JobState::Running, "running"),
    (JobState::Succeeded, "succeeded"),
    (JobState::Failed, "failed"),
    (JobState::Cancelled, "cancelled"),
    (JobState::Held, "held"),
];

/// The name of a state; `unknown` for `JOB_STATE_UNSPECIFIED`.
pub fn name(state: JobState) -> &'static str {
    NAMES.iter().find(|(s, _)| *s == state).map_or("unknown", |(_, n)| n)
}

/// The name of a state given as the number a message carries; `unknown` for any other number.
pub fn name_of(state: i32) -> &'static str {
    JobState::try_from(state).map_or("unknown", name)
}

/// The state of a name (case-insensitive; `canceled` is accepted too).
pub fn parse(name: &str) -> Option<JobState> {
    let name = name.to_ascii_lowercase();
    let name = if name == "canceled" { "cancelled" } else { name.as_str() };
    NAMES.iter().find(|(_, n)| *n == name).map(|(s, _)| *s)
}

/// The names, comma-separated, for messages that list them.
pub fn names_list() -> String {
    NAMES.map(|(_, n)| n).join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_the_enum_names_in_lower_case() {
        for (state, n) in NAMES {
            assert_eq!(state.as_str_name().to_ascii_lowercase(), n);
            assert_eq!((parse(n), parse(&n.to_uppercase())), (Some(state), Some(state)));
            assert_eq!(name_of(state as i32), n);
        }
        assert_eq!(parse("canceled"), Some(JobState::Cancelled));
        assert_eq!((parse("sleeping"), name_of(0), name_of(99)), (None, "unknown", "unknown"));
        assert_eq!(names_list(), "queued, running, succeeded, failed, cancelled, held");
    }
}
