"""Self-enrolment from recruiting platforms (Prolific, MTurk): the /join link, its cap and codes."""
