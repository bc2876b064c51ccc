//! Pose CSV (`t,valid,x,y,z,qw,qx,qy,qz`, receiver in transmitter) read and written as a stream, for `emcal correct`.
