"""Pure geometry over numpy arrays: rigid transforms, sampling, registration, measures."""
