# Truth model of the bundled SITL's quadrotor: a ~1.5 kg, 450-size X frame with 10" props
# on a 4S pack. Read by sitl_sim.physics.load_params(); a user file may set any subset of
# these keys (the rest keep the values below) and any other key is refused.
#
# Derived figures with these values: max thrust 4 * k_thrust * w_max^2 = 32.0 N, thrust/weight
# 2.18, hover command (thrust is linear in the command) m*g / max thrust = 0.460, hover rotor
# speed 678 rad/s, idle rotor speed w_max * sqrt(idle_fraction) = 316 rad/s.

mass: 1.5                       # kg; frame + 4S 5000 mAh pack + companion computer
inertia: [0.0145, 0.0145, 0.026]  # kg m^2, body x y z; a 450 frame with the pack on the centre line
arm_length: 0.225               # m, centre to rotor axis; 450 mm motor-to-motor diagonal
k_thrust: 8.0e-6                # N / (rad/s)^2 per rotor; sets thrust/weight ~2.2 at w_max
k_torque: 1.3e-7                # N m / (rad/s)^2 per rotor; torque/thrust 0.016 m, typical of 10" props
w_max: 1000.0                   # rad/s (9550 rpm) at full command; a 920 kV motor on 4S under load
idle_fraction: 0.1              # command (MOT_SPIN_ARM-like) spinning the rotors at idle: 10 % of max thrust, no lift-off
tau_motor: 0.04                 # s, first-order rotor-speed lag; ESC + rotor inertia of a 10" prop
rotor_drag: 1.5e-4              # N / (m/s) / (rad/s) per rotor; induced drag of the in-plane airspeed, ~0.4 N/(m/s) at hover
drag_linear: [0.05, 0.05, 0.10]   # N / (m/s), body x y z; skin friction, small next to rotor drag
drag_quadratic: [0.03, 0.03, 0.06]  # N / (m/s)^2, body x y z; 0.5 rho Cd A with ~0.05 m^2 frontal, ~0.1 m^2 top area
