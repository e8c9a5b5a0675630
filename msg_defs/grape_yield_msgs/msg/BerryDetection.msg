# One detector box in colour-image pixels (the image named by the array's header).
uint8 CLASS_BERRY=0
uint8 CLASS_BUNCH=1

# Box centre and size, pixels of the full-resolution colour image.
float64 u
float64 v
float64 width
float64 height
# Detector score, 0..1.
float64 score
# CLASS_BERRY or CLASS_BUNCH.
uint8 class_id
