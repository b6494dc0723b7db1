<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription
  fmiVersion="2.0"
  modelName="Quadrotor"
  guid="{8f10679a-cefb-541f-9a5d-0a0d0c0f0001}"
  description="Nonlinear quadrotor (Euler-Lagrange, + configuration) driven by four rotor speeds; states in the order of the paper &quot;Parametrized Model Predictive Control to Quadrotor&quot;"
  author="quadmpc developers"
  version="0.1.0"
  license="MIT"
  generationTool="quadmpc"
  variableNamingConvention="flat"
  numberOfEventIndicators="0">

  <ModelExchange modelIdentifier="Quadrotor" canGetAndSetFMUstate="true" canSerializeFMUstate="true"
    canNotUseMemoryManagementFunctions="false" providesDirectionalDerivative="false">
    <SourceFiles>
      <File name="model.c"/>
      <File name="fmi2Functions.c"/>
    </SourceFiles>
  </ModelExchange>

  <CoSimulation modelIdentifier="Quadrotor" canHandleVariableCommunicationStepSize="true"
    canGetAndSetFMUstate="true" canSerializeFMUstate="true" canNotUseMemoryManagementFunctions="false"
    canInterpolateInputs="false" maxOutputDerivativeOrder="0" providesDirectionalDerivative="false">
    <SourceFiles>
      <File name="model.c"/>
      <File name="fmi2Functions.c"/>
    </SourceFiles>
  </CoSimulation>

  <UnitDefinitions>
    <Unit name="s"><BaseUnit s="1"/></Unit>
    <Unit name="m"><BaseUnit m="1"/></Unit>
    <Unit name="m/s"><BaseUnit m="1" s="-1"/></Unit>
    <Unit name="m/s2"><BaseUnit m="1" s="-2"/></Unit>
    <Unit name="rad"><BaseUnit rad="1"/><DisplayUnit name="deg" factor="57.29577951308232"/></Unit>
    <Unit name="rad/s"><BaseUnit rad="1" s="-1"/><DisplayUnit name="deg/s" factor="57.29577951308232"/></Unit>
    <Unit name="rad/s2"><BaseUnit rad="1" s="-2"/></Unit>
    <Unit name="kg"><BaseUnit kg="1"/></Unit>
    <Unit name="kg.m2"><BaseUnit kg="1" m="2"/></Unit>
    <Unit name="N"><BaseUnit kg="1" m="1" s="-2"/></Unit>
    <Unit name="N.m"><BaseUnit kg="1" m="2" s="-2"/></Unit>
    <Unit name="N.s2"><BaseUnit kg="1" m="1"/></Unit>
    <Unit name="N.m.s2"><BaseUnit kg="1" m="2"/></Unit>
    <Unit name="N.s/m"><BaseUnit kg="1" s="-1"/></Unit>
  </UnitDefinitions>

  <LogCategories>
    <Category name="logStatusWarning" description="Warnings: rotor speed commands outside [0, omega_max]"/>
    <Category name="logStatusError" description="Errors: refused calls, invalid inputs or parameters, diverged state"/>
    <Category name="logCalls" description="Function calls"/>
  </LogCategories>

  <DefaultExperiment startTime="0" stopTime="10" stepSize="0.05"/>

  <ModelVariables>
    <!-- index 1 --> <ScalarVariable name="time" valueReference="0" causality="independent" variability="continuous" description="Simulation time"><Real unit="s"/></ScalarVariable>
    <!-- index 2 --> <ScalarVariable name="x" valueReference="1" causality="output" variability="continuous" initial="exact" description="Position x, inertial frame"><Real unit="m" start="0"/></ScalarVariable>
    <!-- index 3 --> <ScalarVariable name="x_dot" valueReference="2" causality="output" variability="continuous" initial="exact" description="Velocity along x"><Real unit="m/s" derivative="2" start="0"/></ScalarVariable>
    <!-- index 4 --> <ScalarVariable name="y" valueReference="3" causality="output" variability="continuous" initial="exact" description="Position y, inertial frame"><Real unit="m" start="0"/></ScalarVariable>
    <!-- index 5 --> <ScalarVariable name="y_dot" valueReference="4" causality="output" variability="continuous" initial="exact" description="Velocity along y"><Real unit="m/s" derivative="4" start="0"/></ScalarVariable>
    <!-- index 6 --> <ScalarVariable name="z" valueReference="5" causality="output" variability="continuous" initial="exact" description="Altitude z, inertial frame, up positive"><Real unit="m" start="10"/></ScalarVariable>
    <!-- index 7 --> <ScalarVariable name="z_dot" valueReference="6" causality="output" variability="continuous" initial="exact" description="Vertical velocity"><Real unit="m/s" derivative="6" start="0"/></ScalarVariable>
    <!-- index 8 --> <ScalarVariable name="phi" valueReference="7" causality="output" variability="continuous" initial="exact" description="Roll angle (Z-Y-X Euler)"><Real unit="rad" displayUnit="deg" start="0"/></ScalarVariable>
    <!-- index 9 --> <ScalarVariable name="phi_dot" valueReference="8" causality="output" variability="continuous" initial="exact" description="Roll rate (Euler angle derivative)"><Real unit="rad/s" derivative="8" start="0"/></ScalarVariable>
    <!-- index 10 --> <ScalarVariable name="theta" valueReference="9" causality="output" variability="continuous" initial="exact" description="Pitch angle; |theta| must stay below 85 deg"><Real unit="rad" displayUnit="deg" start="0"/></ScalarVariable>
    <!-- index 11 --> <ScalarVariable name="theta_dot" valueReference="10" causality="output" variability="continuous" initial="exact" description="Pitch rate (Euler angle derivative)"><Real unit="rad/s" derivative="10" start="0"/></ScalarVariable>
    <!-- index 12 --> <ScalarVariable name="psi" valueReference="11" causality="output" variability="continuous" initial="exact" description="Yaw angle"><Real unit="rad" displayUnit="deg" start="0"/></ScalarVariable>
    <!-- index 13 --> <ScalarVariable name="psi_dot" valueReference="12" causality="output" variability="continuous" initial="exact" description="Yaw rate (Euler angle derivative)"><Real unit="rad/s" derivative="12" start="0"/></ScalarVariable>
    <!-- index 14 --> <ScalarVariable name="x_ddot" valueReference="13" causality="local" variability="continuous" initial="calculated" description="Acceleration along x"><Real unit="m/s2" derivative="3"/></ScalarVariable>
    <!-- index 15 --> <ScalarVariable name="y_ddot" valueReference="14" causality="local" variability="continuous" initial="calculated" description="Acceleration along y"><Real unit="m/s2" derivative="5"/></ScalarVariable>
    <!-- index 16 --> <ScalarVariable name="z_ddot" valueReference="15" causality="local" variability="continuous" initial="calculated" description="Vertical acceleration"><Real unit="m/s2" derivative="7"/></ScalarVariable>
    <!-- index 17 --> <ScalarVariable name="phi_ddot" valueReference="16" causality="local" variability="continuous" initial="calculated" description="Roll acceleration"><Real unit="rad/s2" derivative="9"/></ScalarVariable>
    <!-- index 18 --> <ScalarVariable name="theta_ddot" valueReference="17" causality="local" variability="continuous" initial="calculated" description="Pitch acceleration"><Real unit="rad/s2" derivative="11"/></ScalarVariable>
    <!-- index 19 --> <ScalarVariable name="psi_ddot" valueReference="18" causality="local" variability="continuous" initial="calculated" description="Yaw acceleration"><Real unit="rad/s2" derivative="13"/></ScalarVariable>
    <!-- index 20 --> <ScalarVariable name="omega1" valueReference="19" causality="input" variability="continuous" description="Rotor 1 speed command (front, -x side); saturated to [0, omega_max] in the plant"><Real unit="rad/s" start="199.85208322798385"/></ScalarVariable>
    <!-- index 21 --> <ScalarVariable name="omega2" valueReference="20" causality="input" variability="continuous" description="Rotor 2 speed command; saturated to [0, omega_max] in the plant"><Real unit="rad/s" start="199.85208322798385"/></ScalarVariable>
    <!-- index 22 --> <ScalarVariable name="omega3" valueReference="21" causality="input" variability="continuous" description="Rotor 3 speed command; saturated to [0, omega_max] in the plant"><Real unit="rad/s" start="199.85208322798385"/></ScalarVariable>
    <!-- index 23 --> <ScalarVariable name="omega4" valueReference="22" causality="input" variability="continuous" description="Rotor 4 speed command; saturated to [0, omega_max] in the plant"><Real unit="rad/s" start="199.85208322798385"/></ScalarVariable>
    <!-- index 24 --> <ScalarVariable name="F_ext_x" valueReference="23" causality="input" variability="continuous" description="External force along x, inertial frame (wind)"><Real unit="N" start="0"/></ScalarVariable>
    <!-- index 25 --> <ScalarVariable name="F_ext_y" valueReference="24" causality="input" variability="continuous" description="External force along y, inertial frame (wind)"><Real unit="N" start="0"/></ScalarVariable>
    <!-- index 26 --> <ScalarVariable name="F_ext_z" valueReference="25" causality="input" variability="continuous" description="External force along z, inertial frame"><Real unit="N" start="0"/></ScalarVariable>
    <!-- index 27 --> <ScalarVariable name="tau_ext_phi" valueReference="26" causality="input" variability="continuous" description="External torque about the body x axis"><Real unit="N.m" start="0"/></ScalarVariable>
    <!-- index 28 --> <ScalarVariable name="tau_ext_theta" valueReference="27" causality="input" variability="continuous" description="External torque about the body y axis"><Real unit="N.m" start="0"/></ScalarVariable>
    <!-- index 29 --> <ScalarVariable name="tau_ext_psi" valueReference="28" causality="input" variability="continuous" description="External torque about the body z axis"><Real unit="N.m" start="0"/></ScalarVariable>
    <!-- index 30 --> <ScalarVariable name="omega1_actual" valueReference="29" causality="output" variability="continuous" initial="calculated" description="Rotor 1 speed acting on the body (saturated, lagged)"><Real unit="rad/s"/></ScalarVariable>
    <!-- index 31 --> <ScalarVariable name="omega2_actual" valueReference="30" causality="output" variability="continuous" initial="calculated" description="Rotor 2 speed acting on the body (saturated, lagged)"><Real unit="rad/s"/></ScalarVariable>
    <!-- index 32 --> <ScalarVariable name="omega3_actual" valueReference="31" causality="output" variability="continuous" initial="calculated" description="Rotor 3 speed acting on the body (saturated, lagged)"><Real unit="rad/s"/></ScalarVariable>
    <!-- index 33 --> <ScalarVariable name="omega4_actual" valueReference="32" causality="output" variability="continuous" initial="calculated" description="Rotor 4 speed acting on the body (saturated, lagged)"><Real unit="rad/s"/></ScalarVariable>
    <!-- index 34 --> <ScalarVariable name="m" valueReference="33" causality="parameter" variability="fixed" initial="exact" description="Mass (> 0)"><Real unit="kg" min="0" start="0.486"/></ScalarVariable>
    <!-- index 35 --> <ScalarVariable name="l" valueReference="34" causality="parameter" variability="fixed" initial="exact" description="Arm length, centre to rotor (> 0)"><Real unit="m" min="0" start="0.25"/></ScalarVariable>
    <!-- index 36 --> <ScalarVariable name="b" valueReference="35" causality="parameter" variability="fixed" initial="exact" description="Thrust coefficient, f_i = b omega_i^2 (> 0)"><Real unit="N.s2" min="0" start="2.9842e-05"/></ScalarVariable>
    <!-- index 37 --> <ScalarVariable name="d" valueReference="36" causality="parameter" variability="fixed" initial="exact" description="Drag-torque coefficient, tauM_i = d omega_i^2 (>= 0)"><Real unit="N.m.s2" min="0" start="3.232e-07"/></ScalarVariable>
    <!-- index 38 --> <ScalarVariable name="Ixx" valueReference="37" causality="parameter" variability="fixed" initial="exact" description="Body inertia about x (> 0)"><Real unit="kg.m2" min="0" start="0.0038278"/></ScalarVariable>
    <!-- index 39 --> <ScalarVariable name="Iyy" valueReference="38" causality="parameter" variability="fixed" initial="exact" description="Body inertia about y (> 0)"><Real unit="kg.m2" min="0" start="0.0038278"/></ScalarVariable>
    <!-- index 40 --> <ScalarVariable name="Izz" valueReference="39" causality="parameter" variability="fixed" initial="exact" description="Body inertia about z (> 0)"><Real unit="kg.m2" min="0" start="0.0076566"/></ScalarVariable>
    <!-- index 41 --> <ScalarVariable name="Jr" valueReference="40" causality="parameter" variability="fixed" initial="exact" description="Rotor inertia, gyroscopic term (>= 0)"><Real unit="kg.m2" min="0" start="2.8385e-05"/></ScalarVariable>
    <!-- index 42 --> <ScalarVariable name="g" valueReference="41" causality="parameter" variability="fixed" initial="exact" description="Gravity"><Real unit="m/s2" start="9.81"/></ScalarVariable>
    <!-- index 43 --> <ScalarVariable name="A_x" valueReference="42" causality="parameter" variability="fixed" initial="exact" description="Linear translational drag along x (>= 0; Madani and Benallegue: 5.567e-4)"><Real unit="N.s/m" min="0" start="0"/></ScalarVariable>
    <!-- index 44 --> <ScalarVariable name="A_y" valueReference="43" causality="parameter" variability="fixed" initial="exact" description="Linear translational drag along y (>= 0; Madani and Benallegue: 5.567e-4)"><Real unit="N.s/m" min="0" start="0"/></ScalarVariable>
    <!-- index 45 --> <ScalarVariable name="A_z" valueReference="44" causality="parameter" variability="fixed" initial="exact" description="Linear translational drag along z (>= 0; Madani and Benallegue: 6.354e-4)"><Real unit="N.s/m" min="0" start="0"/></ScalarVariable>
    <!-- index 46 --> <ScalarVariable name="omega_max" valueReference="45" causality="parameter" variability="fixed" initial="exact" description="Largest rotor speed (> 0); commands are saturated to [0, omega_max]"><Real unit="rad/s" min="0" start="250"/></ScalarVariable>
    <!-- index 47 --> <ScalarVariable name="tau_rotor" valueReference="46" causality="parameter" variability="fixed" initial="exact" description="First-order rotor lag time constant (0 = ideal rotor; > 0 co-simulation only)"><Real unit="s" min="0" start="0"/></ScalarVariable>
    <!-- index 48 --> <ScalarVariable name="max_step" valueReference="47" causality="parameter" variability="fixed" initial="exact" description="Longest RK4 sub-step inside fmi2DoStep (> 0)"><Real unit="s" min="0" start="0.001"/></ScalarVariable>
    <!-- index 49 --> <ScalarVariable name="omega_hover" valueReference="48" causality="calculatedParameter" variability="fixed" initial="calculated" description="Hover rotor speed sqrt(m g / (4 b))"><Real unit="rad/s"/></ScalarVariable>
  </ModelVariables>

  <ModelStructure>
    <Outputs>
      <Unknown index="2"/> <Unknown index="3"/> <Unknown index="4"/> <Unknown index="5"/>
      <Unknown index="6"/> <Unknown index="7"/> <Unknown index="8"/> <Unknown index="9"/>
      <Unknown index="10"/> <Unknown index="11"/> <Unknown index="12"/> <Unknown index="13"/>
      <Unknown index="30"/> <Unknown index="31"/> <Unknown index="32"/> <Unknown index="33"/>
    </Outputs>
    <Derivatives>
      <Unknown index="3"/> <Unknown index="14"/> <Unknown index="5"/> <Unknown index="15"/>
      <Unknown index="7"/> <Unknown index="16"/> <Unknown index="9"/> <Unknown index="17"/>
      <Unknown index="11"/> <Unknown index="18"/> <Unknown index="13"/> <Unknown index="19"/>
    </Derivatives>
    <InitialUnknowns>
      <Unknown index="14"/> <Unknown index="15"/> <Unknown index="16"/> <Unknown index="17"/>
      <Unknown index="18"/> <Unknown index="19"/> <Unknown index="30"/> <Unknown index="31"/>
      <Unknown index="32"/> <Unknown index="33"/> <Unknown index="49"/>
    </InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
