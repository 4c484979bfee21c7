# The latest decisions, newest first (inv_view, published on every decision).
std_msgs/Header header
DecisionRow[] rows
