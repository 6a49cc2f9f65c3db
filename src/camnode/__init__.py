"""The camera side: space partition, im_overlap, cost rows, and the camnode process."""
