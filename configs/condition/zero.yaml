# No control at all (u = 0 on every input): the plant left to itself under the same noise.
controller: zero
