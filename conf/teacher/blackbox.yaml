# Does not see lambda_t: demonstrates from the start state where the learner's value under the
# true reward falls furthest short of the expert's.
name: blackbox
