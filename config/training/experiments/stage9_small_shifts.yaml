# Experiment, not shipped: stage9_uniform_1660.yaml with the hard negatives weighted towards small moves. The
# triplets whose moved object's box centre shifts less than 40 px (of the 224-px frame) between the positive
# and the negative view, where the shipped encoder is near chance (1,950 of 3,596), are drawn 3 times as often,
# so they are 78 % of the hard negatives instead of 54 %. On 100 val rooms 65.7 % retrieval (the uniform
# control 64.9, shipped 65.7), on test 66.3 (66.0, 65.2); under 20 px no gain over the control (docs/encoders.md).
base: stage9_uniform_1660.yaml
small_shift_weight: 3
small_shift_px: 40.0
