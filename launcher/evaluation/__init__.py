"""Pure evaluation functions of paper section 4.5: rotated BEV IoU, matching, ADE/FDE/MR/TSR."""
