-- Which of the patient's hands the condition being treated affects: 'right', 'left' or 'both'.
-- NULL is "not recorded" (the API's AFFECTED_HANDS_UNSPECIFIED), which every existing patient
-- gets. It decides the TAM normal when metrics are read (README, "Choices"); no stored metrics
-- change with it.
--
-- Portable like 0001: a nullable TEXT column with a CHECK, added in place.
ALTER TABLE patients ADD COLUMN affected_hands TEXT NULL CHECK (affected_hands IN ('right', 'left', 'both'));
