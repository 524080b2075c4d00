"""A quadratic surface over the colour-camera grid (served held-out shares from the logs beside this file); its stationary point.

Usage: python3 fit.py (numpy)
"""
import glob, os, re
import numpy as np
rows=[]
for f in glob.glob(os.path.join(os.path.dirname(os.path.abspath(__file__)), 'colour-*.log')):
    m=re.search(r'f(\d+)_cx(\d+)_cy(\d+)',f); F,X,Y=map(float,m.groups())
    s=open(f).read()
    m2=re.search(r'held out, pooled: ([\d.]+) % within 5 cm / 5 deg, ([\d.]+) % within 10 cm',s)
    a,b=map(float,m2.groups()); rows.append((F,X,Y,a,b))
rows.sort()
A=np.array(rows); print(len(A))
F,X,Y=(A[:,0]-525)/10,(A[:,1]-320)/8,(A[:,2]-240)/8
for name,z in [('5/5',A[:,3]),('10/10',A[:,4]),('sum',A[:,3]+A[:,4])]:
    M=np.stack([np.ones_like(F),F,X,Y,F*F,X*X,Y*Y,F*X,F*Y,X*Y],1)
    c,res,_,_=np.linalg.lstsq(M,z,rcond=None)
    pred=M@c; rms=np.sqrt(np.mean((pred-z)**2))
    # stationary point
    H=np.array([[2*c[4],c[7],c[8]],[c[7],2*c[5],c[9]],[c[8],c[9],2*c[6]]]); g=c[1:4]
    try: s=np.linalg.solve(H,-g)
    except: s=None
    print(name,'rms resid',round(rms,2),'eig H',np.round(np.linalg.eigvalsh(H),2),'stationary f,cx,cy',np.round(s*[10,8,8]+[525,320,240],1) if s is not None else None,
          'pred there',round(float(np.array([1,*s,s[0]**2,s[1]**2,s[2]**2,s[0]*s[1],s[0]*s[2],s[1]*s[2]])@c),1))
    for r,p in zip(rows,pred): pass
