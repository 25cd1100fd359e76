"""What a participant does: the labelling API (routes), the page and its way through a study
(pages, flow, study), and who is let in to label when (admission, capacity)."""
