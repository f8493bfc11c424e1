"""Pictures with cv2 only: a run's episode figure and the top-down drawing of a recorded episode."""
