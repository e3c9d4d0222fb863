def write_dpomdp(f): pass
